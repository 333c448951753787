"""A run without TensorBoard leaves nothing in the system's temporary directory."""

import tempfile

import gymnasium as gym
import pytest
from stable_baselines3 import PPO

from trainer.library.sb3_logs import without_stray_logs


def _ppo(**kwargs) -> PPO:
    return PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=32, batch_size=32, n_epochs=1,
               seed=0, device="cpu", **kwargs)


def _sb3_folders(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("SB3-"))


@pytest.fixture
def temp_dir(tmp_path, monkeypatch):
    folder = tmp_path / "system-tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    return folder


def test_plain_sb3_leaves_a_folder_per_learn_call_and_ours_leaves_none(temp_dir):
    plain = _ppo()
    plain.learn(32)
    left = _sb3_folders(temp_dir)
    assert len(left) == 1  # what the helper prevents

    ours = without_stray_logs(_ppo())
    ours.learn(32)
    ours.learn(32, reset_num_timesteps=False)
    assert _sb3_folders(temp_dir) == left
    assert ours.num_timesteps == 64


def test_a_tensorboard_run_keeps_its_own_logger(temp_dir, tmp_path):
    model = without_stray_logs(_ppo(tensorboard_log=str(tmp_path / "tb")))
    model.learn(32, tb_log_name="run")
    assert _sb3_folders(temp_dir) == []
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


def test_the_training_models_come_without_stray_logs(temp_dir, tmp_path):
    from trainer.library.training import TrainConfig, build_model

    model = build_model(TrainConfig(task="cartpole", algo="ppo", steps=64, n_envs=1,
                                    out=str(tmp_path / "run"), tensorboard=False,
                                    progress=False))
    assert model._custom_logger and model.logger.dir is None
