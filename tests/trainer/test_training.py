"""SB3 integration, pixel tasks and the train command on real (short) training runs."""

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DDPG, DQN, PPO, SAC

from shaders.encoder_file import EncoderFile
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from trainer.library.extractor import MiniConvExtractor, nature_cnn_macs, spec_for_observation
from trainer.library.parity import torch_vs_executor
from trainer.library.pixel_envs import make_pixel_env
from trainer.library.training import TrainConfig, find_extractor, train


class TinyImageEnv(gym.Env):
    """A cheap 84x84x9 image task so each algorithm's smoke run takes seconds."""

    def __init__(self, continuous: bool) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (84, 84, 9), np.uint8)
        self.action_space = (gym.spaces.Box(-1, 1, (1,), np.float32) if continuous
                             else gym.spaces.Discrete(2))
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.integers(0, 256, (84, 84, 9), dtype=np.uint8), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.integers(0, 256, (84, 84, 9), dtype=np.uint8)
        return obs, float(np.asarray(action).sum() > 0), False, self.t >= 20, {}


@pytest.mark.parametrize("algo, continuous", [(PPO, False), (DQN, False), (SAC, True),
                                              (DDPG, True)])
def test_extractor_trains_with_each_algorithm(algo, continuous):
    kwargs = dict(policy_kwargs=dict(features_extractor_class=MiniConvExtractor,
                                     features_extractor_kwargs=dict(preset="miniconv-4",
                                                                    features_dim=32)),
                  seed=0)
    if algo is PPO:
        kwargs.update(n_steps=32, batch_size=32, n_epochs=1)
    else:
        kwargs.update(buffer_size=200, learning_starts=16, batch_size=16)
    model = algo("CnnPolicy", TinyImageEnv(continuous), **kwargs)
    extractor = find_extractor(model)
    before = {k: v.clone() for k, v in extractor.encoder.state_dict().items()}
    model.learn(64)
    after = extractor.encoder.state_dict()
    assert isinstance(extractor, MiniConvExtractor)
    assert any(not (before[k] == after[k]).all() for k in before), "encoder did not train"


def test_extractor_refuses_non_image_observations():
    with pytest.raises(ValueError, match="expected a uint8 Box"):
        spec_for_observation(gym.spaces.Box(0, 1, (4,), np.float32))
    with pytest.raises(ValueError, match="observation channels = 8: must be 3 \\* frame_stack"):
        spec_for_observation(gym.spaces.Box(0, 255, (8, 84, 84), np.uint8))
    with pytest.raises(ValueError, match="preset 'tiny' is unknown"):
        spec_for_observation(gym.spaces.Box(0, 255, (9, 84, 84), np.uint8), preset="tiny")


@pytest.mark.parametrize("task", ["cartpole", "pendulum", "minigrid-doorkey"])
def test_pixel_tasks_are_84x84_rgb_stacked_3_deep(task):
    env = make_pixel_env(task)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (84, 84, 9) and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[..., :3], obs[..., 6:9])  # reset fills the stack
    obs2, *_ = env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs2[..., :3], obs[..., 3:6])  # oldest frame dropped
    assert obs.std() > 0


def test_miniconv_needs_at_least_5x_fewer_macs_than_nature_cnn():
    for preset in ("miniconv-4", "miniconv-16"):
        assert nature_cnn_macs((9, 84, 84)) / get_preset(preset).macs >= 5


def test_train_saves_model_and_device_facing_weights(tmp_path):
    cfg = TrainConfig(algo="ppo", task="cartpole", encoder="miniconv-4", steps=256, seed=3,
                      out=str(tmp_path), n_envs=2, progress=False, tensorboard=True)
    model, out = train(cfg)
    assert (out / "model.zip").exists() and list((out / "tb").rglob("events.out.tfevents*"))
    saved = EncoderFile.load(out)
    assert saved.metadata["algo"] == "ppo" and saved.head is not None
    env = make_pixel_env("cartpole")
    stacks = [env.reset(seed=1)[0]] + [env.step(i % 2)[0] for i in range(20)]
    parity = torch_vs_executor(find_extractor(model).encoder,
                               NumpyExecutor(saved.spec, saved.weights), np.stack(stacks))
    assert parity.ok(), parity.line("trained preset")
    # A weight file that no longer matches its manifest is refused before anything runs.
    manifest = json.loads((out / "encoder.json").read_text())
    (out / "encoder.safetensors").write_bytes(b"\0" * 16)
    with pytest.raises(ValueError, match="encoder.safetensors: sha256"):
        EncoderFile.load(out)
    assert manifest["weights"]["file"] == "encoder.safetensors"


def test_bad_train_config_names_the_field():
    with pytest.raises(ValueError, match="algo = 'rainbow'"):
        TrainConfig(algo="rainbow").validate()
    with pytest.raises(ValueError, match="encoder = 'resnet'"):
        TrainConfig(encoder="resnet").validate()
    with pytest.raises(ValueError, match="steps = 0: must be >= 1"):
        TrainConfig(steps=0).validate()


def test_train_with_the_area_filter_and_crop_records_them_for_the_device(tmp_path, capsys):
    """`train --filter area --crop`: the run trains on those frames and export hands the same
    preprocess to the device's bundle."""
    from device.command_line import main
    from trainer.library.pixel_envs import task_preprocess

    out = tmp_path / "run"
    assert main(["train", "--steps", "128", "--n-envs", "2", "--filter", "area", "--crop",
                 "--no-progress", "--out", str(out)]) == 0
    saved = EncoderFile.load(out)
    assert saved.metadata["preprocess"] == task_preprocess("cartpole", "area", True).to_dict()
    assert main(["export", str(out), "--profile", "llvmpipe", "--out",
                 str(tmp_path / "bundle")]) == 0
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert manifest["preprocess"]["filter"] == "area" and manifest["preprocess"]["crop"]
    with pytest.raises(ValueError, match="crop: task 'minigrid-empty' has no crop window"):
        TrainConfig(task="minigrid-empty", algo="ppo", crop=True).validate()
