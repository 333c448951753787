"""Pixel CartPole's direct drawing gives exactly the pixels of render() then the resize."""

import gymnasium as gym
import numpy as np
import pytest

from shaders.preprocess import preprocess_frame
from trainer.library.pixel_envs import PixelObservation, make_pixel_env


def reference(env: gym.Env) -> np.ndarray:
    return preprocess_frame(np.asarray(env.unwrapped.render()), 84, 84)[..., :3]


def test_direct_frames_equal_render_over_random_play():
    env = PixelObservation(gym.make("CartPole-v1", render_mode="rgb_array"))
    assert env.frames is not None
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    episodes = 0
    for step in range(400):
        assert obs.dtype == np.uint8 and obs.shape == (84, 84, 3)
        np.testing.assert_array_equal(obs, reference(env), err_msg=f"step {step}")
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset(seed=step)
    assert episodes >= 5  # frames near the termination angles and positions were compared


@pytest.mark.parametrize("state", [(-2.4, 0.0, -0.21, 0.0), (2.4, 0.0, 0.21, 0.0),
                                   (0.0, 0.0, 0.0, 0.0), (-1.1, 0.0, 3.0, 0.0)])
def test_direct_frames_equal_render_at_extreme_states(state):
    env = PixelObservation(gym.make("CartPole-v1", render_mode="rgb_array"))
    env.reset(seed=0)
    env.unwrapped.state = np.array(state)
    np.testing.assert_array_equal(env.observation(None), reference(env))


def test_general_path_is_kept_on_request_and_gives_the_same_stacks():
    fast, general = make_pixel_env("cartpole"), make_pixel_env("cartpole", direct_render=False)
    assert general.env.frames is None
    a, _ = fast.reset(seed=1)
    b, _ = general.reset(seed=1)
    for action in [0, 1, 1, 0, 1, 1, 1, 0]:
        np.testing.assert_array_equal(a, b)
        a = fast.step(action)[0]
        b = general.step(action)[0]
    np.testing.assert_array_equal(a, b)
