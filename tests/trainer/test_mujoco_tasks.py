"""The thesis's pixel tasks (walker2d, hopper: MuJoCo on EGL; pendulum: classic control): the
cheap renderer's frames, the observation the encoders take, a tiny training run and a tiny
distillation from the MuJoCo state, and one line where MuJoCo has no GL."""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import trainer.library.pixel_envs  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)

pytest.importorskip("mujoco")


def rollout_frames(task: str, seed: int, steps: int) -> tuple[list[np.ndarray], list[float]]:
    """The newest frame after each of ``steps`` seeded random steps, and each step's seconds."""
    from trainer.library.pixel_envs import make_pixel_env

    env = make_pixel_env(task)
    try:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        frames, times = [obs[..., -3:].copy()], []
        for _ in range(steps):
            t0 = time.perf_counter()
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            times.append(time.perf_counter() - t0)
            frames.append(obs[..., -3:].copy())
            if terminated or truncated:
                break
        return frames, times
    finally:
        env.close()


def test_the_cheap_renderer_gives_fast_deterministic_84x84_frames():
    first, times = rollout_frames("walker2d", 3, 40)
    again, _ = rollout_frames("walker2d", 3, 40)
    other, _ = rollout_frames("walker2d", 4, 40)
    assert first[0].shape == (84, 84, 3) and first[0].dtype == np.uint8
    assert len(first) == len(again) > 10
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(first, other, strict=False))
    # MuJoCo's default scene costs 60-100 ms per step+render at 84x84 here; the cheap one ~1-10
    assert float(np.median(times)) < 0.030, np.median(times)


@pytest.mark.parametrize("task", ["walker2d", "hopper", "pendulum"])
def test_each_thesis_task_gives_the_pixel_observation_the_encoders_take(task):
    import torch

    from trainer.library.extractor import ENCODERS, policy_kwargs_for
    from trainer.library.pixel_envs import make_pixel_env

    env = make_pixel_env(task)
    try:
        obs, _ = env.reset(seed=0)
        assert env.observation_space.shape == obs.shape == (84, 84, 9)
        assert obs.dtype == env.observation_space.dtype == np.uint8
        assert env.action_space.__class__.__name__ == "Box"
        from stable_baselines3.common.preprocessing import is_image_space

        assert is_image_space(env.observation_space)
        batch = torch.from_numpy(obs.transpose(2, 0, 1)[None].astype(np.float32))
        space = __import__("gymnasium").spaces.Box(0, 255, (9, 84, 84), np.uint8)
        for encoder in ENCODERS:
            kwargs = policy_kwargs_for(encoder, 32)
            extractor = kwargs["features_extractor_class"](
                space, **kwargs["features_extractor_kwargs"])
            assert extractor(batch / 255.0).shape == (1, 32), encoder
    finally:
        env.close()


def test_a_tiny_walker2d_ppo_run_writes_the_run_files(tmp_path):
    from device.command_line import main

    out = tmp_path / "run"
    status = main(["train", "--task", "walker2d", "--algo", "ppo", "--encoder", "miniconv-4",
                   "--steps", "128", "--n-envs", "1", "--no-progress", "--out", str(out)])
    assert status == 0
    for name in ("model.zip", "train.json", "encoder.json"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "encoder.json").read_text())
    assert "walker2d" in json.dumps(meta)
    assert json.loads((out / "train.json").read_text())["task"] == "walker2d"


def test_hopper_distils_from_its_state(tmp_path):
    from trainer.lab.distillation.state_distill import DistillConfig, distill, mujoco_state
    from trainer.library.pixel_envs import make_pixel_env
    from trainer.library.training import TrainConfig

    env = make_pixel_env("hopper")
    try:
        env.reset(seed=0)
        state = mujoco_state(env.unwrapped)
        assert state.shape == (11,)  # Hopper-v5's state observation: qpos[1:], qvel
    finally:
        env.close()
    cfg = TrainConfig(task="hopper", algo="ppo", steps=64, n_envs=1, out=str(tmp_path / "d"),
                      progress=False, tensorboard=False)
    dcfg = DistillConfig(teacher_steps=200, rounds=2, eval_episodes=1, n_envs=2)
    result = distill(cfg, dcfg)
    assert len(result.rounds) == 2 and result.rounds[-1].samples == 64
    assert np.isfinite(result.rounds[-1].loss)
    for name in ("model.zip", "encoder.json", "teacher.zip"):
        assert (tmp_path / "d" / name).is_file(), name


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None,
                    reason="OSMesa is installed here, so MUJOCO_GL=osmesa renders")
def test_mujoco_on_a_missing_gl_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "device.command_line", "train", "--task", "walker2d", "--algo",
         "ppo", "--steps", "10", "--no-progress", "--out", str(tmp_path / "run")],
        env={**{k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"},
             "MUJOCO_GL": "osmesa"}, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("INFO ")]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("pinfactory train: error: task 'walker2d': MuJoCo cannot load "
                               "its GL with MUJOCO_GL=osmesa"), lines[0]
    assert not (tmp_path / "run").exists()
