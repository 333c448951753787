"""PPO with a privileged critic on a tiny budget: the critic reads the state and the actor does
not, both learn, the saved run is a plain split policy that `export` and `serve` take, and the
run evaluates, checkpoints and resumes as a plain one."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from device.command_line import main
from tests.trainer.cli_support import call, call_output
from trainer.lab.distillation.privileged_critic import (
    PrivilegedCriticPolicy,
    load_privileged,
    train_with_critic,
)
from trainer.lab.distillation.state_distill import STATE_TEACHERS
from trainer.library.training import TrainConfig


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A privileged-critic run of 256 steps, and the untrained model's weights beside it."""
    from trainer.lab.distillation.privileged_critic import build_privileged_model

    out = tmp_path_factory.mktemp("critic") / "run"
    cfg = TrainConfig(steps=256, seed=0, out=str(out), n_envs=2, progress=False,
                      tensorboard=False, filter="area", crop=True)
    before = {k: v.clone() for k, v in build_privileged_model(cfg).policy.state_dict().items()}
    plain, run_dir = train_with_critic(cfg, critic="state")
    return cfg, before, plain, run_dir


def _obs(policy: PrivilegedCriticPolicy, seed: int) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, (3, *policy.observation_space["pixels"].shape), np.uint8)
    state = rng.normal(size=(3, *policy.observation_space["state"].shape)).astype(np.float32)
    return {"pixels": torch.from_numpy(pixels).float(), "state": torch.from_numpy(state)}


def test_the_critic_reads_the_state_and_the_actor_only_pixels(trained):
    cfg, _, _, run_dir = trained
    policy = load_privileged(run_dir, cfg).policy
    assert isinstance(policy, PrivilegedCriticPolicy)
    a, b = _obs(policy, 0), _obs(policy, 1)
    same_pixels = {"pixels": a["pixels"], "state": b["state"]}
    same_state = {"pixels": b["pixels"], "state": a["state"]}
    with torch.no_grad():
        logits = policy.get_distribution(a).distribution.logits
        # another state, the same pixels: the actor acts the same, the critic values otherwise
        assert torch.equal(policy.get_distribution(same_pixels).distribution.logits, logits)
        assert not torch.allclose(policy.predict_values(same_pixels), policy.predict_values(a))
        # other pixels, the same state: the same value, another action distribution
        assert torch.equal(policy.predict_values(same_state), policy.predict_values(a))
        assert not torch.allclose(policy.get_distribution(same_state).distribution.logits,
                                  logits)


def test_training_moves_the_actor_encoder_and_the_state_critic(trained, tmp_path):
    cfg, before, _, run_dir = trained
    after = load_privileged(run_dir, cfg).policy.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    for prefix in ("pi_features_extractor.inner.encoder.", "pi_features_extractor.inner.head.",
                   "vf_features_extractor.linear.", "action_net.", "value_net."):
        assert any(k.startswith(prefix) for k in moved), f"no gradient reached {prefix}"


def test_the_saved_run_is_the_plain_split_policy_export_and_serve_take(trained, tmp_path):
    from stable_baselines3 import PPO

    from shaders.encoder_file import EncoderFile
    from trainer.library.serve.heads import PolicyHead

    cfg, _, plain, run_dir = trained
    for name in ("model.zip", "train.json", "encoder.json", "encoder.safetensors",
                 "head.safetensors", "train_state.json", "train_state_policy.safetensors"):
        assert (run_dir / name).is_file(), name
    assert json.loads((run_dir / "train.json").read_text())["critic"] == "state"
    saved = PPO.load(run_dir / "model.zip", device="cpu")
    assert type(saved.policy).__name__ == "ActorCriticCnnPolicy"
    assert saved.observation_space.shape == (9, 84, 84)
    assert not (run_dir / "privileged.zip").exists()  # nothing a loader would unpickle
    privileged = load_privileged(run_dir, cfg).policy
    obs = _obs(privileged, 2)
    with torch.no_grad():  # the deployed actor is the privileged model's actor
        np.testing.assert_allclose(
            saved.policy.get_distribution(obs["pixels"]).distribution.logits.numpy(),
            privileged.get_distribution(obs).distribution.logits.numpy(), rtol=0, atol=1e-6)
    head = PolicyHead.load(run_dir)
    assert head.preprocess == cfg.preprocess()
    assert EncoderFile.load(run_dir).metadata["preprocess"]["filter"] == "area"
    assert main(["export", str(run_dir), "--profile", "llvmpipe", "--out",
                 str(tmp_path / "bundle")]) == 0


@pytest.mark.parametrize("argv, expected", [
    (["--algo", "dqn"], "--critic state: algo = 'dqn': must be ppo or a2c"),
    (["--task", "hopper"], "--critic state: task 'hopper' exposes no state"),
    (["--teacher", "state"], "--critic and --teacher: choose one"),
])
def test_bad_critic_input_is_one_line(argv, expected, tmp_path, capsys, monkeypatch):
    # every task exposes a state today; one without stands in for a task added later
    monkeypatch.delitem(STATE_TEACHERS, "hopper")
    status, err = call(["train", "--critic", "state", "--out", str(tmp_path / "run"),
                        "--no-progress"] + argv, capsys)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert expected in lines[0]
    assert not (tmp_path / "run").exists()


def test_the_critic_of_a_minigrid_task_reads_its_full_grid(tmp_path):
    from trainer.lab.distillation.privileged_critic import build_privileged_model

    cfg = TrainConfig(algo="ppo", task="minigrid-empty", steps=64, n_envs=1, seed=0,
                      out=str(tmp_path / "run"), progress=False, tensorboard=False)
    model = build_privileged_model(cfg)
    obs = model.get_env().reset()
    assert model.observation_space["state"].shape == (8 * 8 * 3 + 2,)  # grid cells, carrying
    assert obs["state"].shape == (1, 8 * 8 * 3 + 2)
    assert obs["pixels"].shape[1:] == (9, 84, 84)


def test_a_critic_run_evaluates_checkpoints_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    tiny = ["--n-envs", "2", "--no-progress", "--no-tensorboard", "--filter", "area", "--crop"]
    status, stdout, err = call_output(["train", "--critic", "state", "--steps", "256", *tiny,
                                       "--eval-every", "256", "--eval-episodes", "2",
                                       "--checkpoint-every", "256", "--out", str(out)], capsys)
    assert status == 0, err
    assert "trained 256 steps" in stdout and "evaluation: " in stdout
    record = json.loads((out / "train.json").read_text())
    assert record["critic"] == "state" and record["complete"] and record["steps_done"] == 256
    assert record["final_eval"]["episodes"] == 2 and record["best_eval"]["step"] == 256
    best = json.loads((out / "best" / "train.json").read_text())
    assert best["critic"] == "state" and (out / "best" / "encoder.json").is_file()
    step = out / "checkpoints" / "step_256"
    assert (step / "model.json").is_file()
    assert (step / "train_state_policy.safetensors").is_file()
    cfg = TrainConfig(steps=256, seed=0, out=str(out), n_envs=2, filter="area", crop=True)
    at_256 = {k: v.clone() for k, v in load_privileged(out, cfg).policy.state_dict().items()}
    # a checkpoint holds the privileged model as it was at that step (for PPO, before the
    # update its rollout ends with, as SB3's own checkpoints)
    saved = load_privileged(step, cfg)
    assert isinstance(saved.policy, PrivilegedCriticPolicy) and saved.num_timesteps == 256
    assert sorted(saved.policy.state_dict()) == sorted(at_256)

    status, err = call(["train", "--resume", str(out), "--critic", "pixels", "--steps", "512"],
                       capsys)
    assert status == 2 and err.strip().splitlines()[-1].endswith(
        f"--resume {out}: --critic pixels, but the run was trained with --critic state; "
        "leave --critic out")
    status, stdout, err = call_output(["train", "--resume", str(out), "--steps", "512",
                                       "--no-progress"], capsys)
    assert status == 0, err
    assert "resumed at step 256" in stdout and "trained 512 steps" in stdout
    record = json.loads((out / "train.json").read_text())
    assert record["critic"] == "state" and record["steps_done"] == 512 and record["complete"]
    resumed = load_privileged(out, replace(cfg, steps=512))
    assert resumed.num_timesteps == 512
    moved = [k for k, v in resumed.policy.state_dict().items() if not torch.equal(v, at_256[k])]
    assert any(k.startswith("vf_features_extractor.") for k in moved)  # the critic trained on
    assert (out / "checkpoints" / "step_512").is_dir()
