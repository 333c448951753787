"""MuJoCo pixel tasks: rendered headless on EGL with the cheap scene settings, and one clear
line where MuJoCo cannot render."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import trainer.library.pixel_envs  # noqa: F401  (sets MUJOCO_GL before MuJoCo is imported)

pytest.importorskip("mujoco")


def test_hopper_frames_come_from_the_cheap_scene():
    import mujoco

    from trainer.library.pixel_envs import make_pixel_env

    env = make_pixel_env("hopper")
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (84, 84, 9) and obs.dtype == np.uint8
        first = obs[..., -3:].copy()
        for _ in range(20):
            obs, *_ = env.step(env.action_space.sample())
        assert obs[..., -3:].std() > 5  # a picture, not a blank buffer
        assert not np.array_equal(obs[..., -3:], first)  # it moves
        unwrapped = env.unwrapped
        assert unwrapped.model.vis.quality.offsamples == 0
        assert unwrapped.model.vis.global_.offwidth == 84
        flags = unwrapped.mujoco_renderer._get_viewer("rgb_array").scn.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG",
                     "mjRND_HAZE"):
            assert flags[getattr(mujoco.mjtRndFlag, flag)] == 0, flag
    finally:
        env.close()


@pytest.mark.parametrize("env, expected", [
    ({"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl.json"},
     "pinfactory train: error: task 'hopper': MuJoCo cannot render headless with MUJOCO_GL=egl"),
    ({"MUJOCO_GL": "nonsense"},
     "pinfactory train: error: task 'hopper': MUJOCO_GL=nonsense: invalid value"),
])
def test_a_mujoco_task_without_a_working_gl_is_one_line(env, expected, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "device.command_line", "train", "--task", "hopper", "--algo", "sac",
         "--steps", "10", "--no-progress", "--out", str(tmp_path / "run")],
        env={**os.environ, "MUJOCO_GL": "egl", **env}, capture_output=True, text=True,
        timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("INFO ")]
    assert len(lines) == 1 and lines[0].startswith(expected), proc.stderr
    assert not (tmp_path / "run").exists()
