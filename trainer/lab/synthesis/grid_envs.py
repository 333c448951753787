"""The environments synthesis runs on: a MiniGrid task seen as its 7x7x3 egocentric view.

``GridView`` keeps MiniGrid's symbolic image (object, colour, state codes) and declares its
true bounds, so Stable-Baselines3 treats it as a plain vector (no image transposition or /255).
``check_env`` refuses, in one line, an environment the pipeline cannot take.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

VIEW_SHAPE = (7, 7, 3)
_HIGH = np.broadcast_to(np.array([10, 5, 2], dtype=np.uint8), VIEW_SHAPE).copy()


class GridView(gym.ObservationWrapper):
    """The image of a MiniGrid observation, uint8 (7, 7, 3), bounded by the code ranges."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(np.zeros(VIEW_SHAPE, np.uint8), _HIGH,
                                                dtype=np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        return np.asarray(observation["image"], dtype=np.uint8)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id)`` (registering MiniGrid) wrapped in ``GridView``; checked first."""
    import minigrid  # noqa: F401  (registers the MiniGrid environments)

    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise ValueError(f"--env={env_id!r}: {exc}") from None
    check_env(env, env_id)
    return GridView(env)


def check_env(env: gym.Env, env_id: str) -> None:
    """ValueError unless ``env`` has discrete actions and a MiniGrid 7x7x3 image view."""
    if not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise ValueError(f"--env={env_id!r}: action space {env.action_space} is not discrete; "
                         "synthesis distils categorical policies (Discrete actions only)")
    space = env.observation_space
    image = space.spaces.get("image") if isinstance(space, gym.spaces.Dict) else None
    if image is None or tuple(image.shape) != VIEW_SHAPE:
        env.close()
        raise ValueError(f"--env={env_id!r}: observation {space} has no 'image' of shape "
                         f"{VIEW_SHAPE}; synthesis needs a MiniGrid egocentric view")


def n_actions(env_id: str) -> int:
    """The number of discrete actions of ``env_id``."""
    env = make_env(env_id)
    try:
        return int(env.action_space.n)
    finally:
        env.close()
