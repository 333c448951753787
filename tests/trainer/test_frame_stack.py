"""One FrameStack: image frames along channels (pixel tasks), flat float32 (CALF)."""

import gymnasium as gym
import numpy as np

from trainer.lab.calf.augment import Augmenter
from trainer.library.pixel_envs import FrameStack


class Frames(gym.Env):
    """(2, 2, 3) uint8 frames filled with the step count."""

    observation_space = gym.spaces.Box(0, 255, (2, 2, 3), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.full((2, 2, 3), self.t, np.uint8), {}

    def step(self, action):
        self.t += 1
        return np.full((2, 2, 3), self.t, np.uint8), 0.0, False, False, {}


def test_images_stack_along_channels_oldest_first():
    env = FrameStack(Frames(), 3)
    obs, _ = env.reset()
    assert env.observation_space == gym.spaces.Box(0, 255, (2, 2, 9), np.uint8)
    assert obs.dtype == np.uint8 and not obs.any()
    env.step(0)
    obs, *_ = env.step(0)
    assert obs[0, 0].tolist() == [0] * 3 + [1] * 3 + [2] * 3


def test_flat_stack_is_the_augmenters_frames():
    env = FrameStack(Frames(), 2, flat=True)
    aug = Augmenter(Frames.observation_space, Frames.action_space, 2, 0, False, 20.0)
    assert env.observation_space == aug.space
    obs, _ = env.reset()
    aug.reset(np.zeros((2, 2, 3), np.uint8))
    assert obs.dtype == np.float32 and obs.shape == (24,)
    np.testing.assert_array_equal(obs, aug.observe(0.0))
    obs, *_ = env.step(0)
    aug.receive(np.ones((2, 2, 3), np.uint8))
    assert obs.tolist() == [0.0] * 12 + [1.0] * 12
    np.testing.assert_array_equal(obs, aug.observe(0.0))
