"""Pixel tasks: classic-control and MiniGrid environments seen as 84x84 RGB frames, 3 deep.

Frames are resized with `shaders.preprocess`, the same function the device's preprocess pass
computes, so a policy trains on exactly the input the device will give it.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from shaders.preprocess import preprocess_frame

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

FRAME_SIZE = 84
FRAME_STACK = 3


class PixelObservation(gym.ObservationWrapper):
    """Replace the observation by the rendered frame resized to (size, size, 3) uint8."""

    def __init__(self, env: gym.Env, size: int = FRAME_SIZE) -> None:
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(f"render_mode = {env.render_mode!r}: PixelObservation needs "
                             "'rgb_array'")
        self.size = size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        return preprocess_frame(np.asarray(self.env.render()), self.size, self.size)[..., :3]


class FrameStack(gym.Wrapper):
    """Stack the last `k` (H, W, 3) frames along channels -> (H, W, 3k), oldest first.

    After reset the stack holds k copies of the first frame, as the device's stack does.
    """

    def __init__(self, env: gym.Env, k: int = FRAME_STACK) -> None:
        super().__init__(env)
        h, w, c = env.observation_space.shape
        self.k = k
        self.frames: deque[np.ndarray] = deque(maxlen=k)
        self.observation_space = gym.spaces.Box(0, 255, (h, w, c * k), np.uint8)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        self.frames.extend([obs] * self.k)
        return self._stacked(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.frames.append(obs)
        return self._stacked(), reward, terminated, truncated, info

    def _stacked(self) -> np.ndarray:
        return np.concatenate(self.frames, axis=-1)


class MiniGridPixels(gym.ObservationWrapper):
    """MiniGrid's partial RGB view (7 tiles of 12 px = 84 px), without the mission string."""

    def __init__(self, env: gym.Env, tile_size: int = FRAME_SIZE // 7) -> None:
        from minigrid.wrappers import ImgObsWrapper, RGBImgPartialObsWrapper

        super().__init__(ImgObsWrapper(RGBImgPartialObsWrapper(env, tile_size=tile_size)))
        self.observation_space = self.env.observation_space

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return observation


PIXEL_TASKS = {
    "cartpole": "CartPole-v1",
    "pendulum": "Pendulum-v1",
    "minigrid-empty": "MiniGrid-Empty-8x8-v0",
    "minigrid-doorkey": "MiniGrid-DoorKey-8x8-v0",
}


def make_pixel_env(task: str, frame_stack: int = FRAME_STACK, **kwargs: Any) -> gym.Env:
    """One of `PIXEL_TASKS` as (84, 84, 3*frame_stack) uint8 observations."""
    if task not in PIXEL_TASKS:
        raise ValueError(f"task {task!r} is unknown; known tasks: {', '.join(PIXEL_TASKS)}")
    env_id = PIXEL_TASKS[task]
    if env_id.startswith("MiniGrid"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)

        env: gym.Env = MiniGridPixels(gym.make(env_id, **kwargs))
    else:
        env = PixelObservation(gym.make(env_id, render_mode="rgb_array", **kwargs))
    return FrameStack(env, frame_stack)
