"""The environments of the CALF experiments, wrapped in the virtual-clock shim.

``ENV_SPECS`` fixes, per environment, the control period, the state augmentation the policy
sees (the same in every training regime and deployment mode, so regimes differ only in the
link they train on), and how success is judged:

- ``cartpole``: CartPole-v1 state observations, 20 ms period, a 4-frame stack of received
  observations, the last 12 actions sent (240 ms: beyond the Wi-Fi-degraded round trip's
  p95), and the observation's age; PPO with an MLP. Success is a return of at least 475.
- ``doorkey``: MiniGrid-DoorKey-8x8-v0 symbolic view (7x7x3 object/colour/state codes,
  flattened), 50 ms period, the last 4 actions sent and the age; RecurrentPPO with an LSTM.
  Success is reaching the goal (a positive reward).
- ``doorkey-5x5``: the same on MiniGrid-DoorKey-5x5-v0, a smaller map that PPO solves in a
  budget a shared CPU affords.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from trainer.calf.models import EdgeModel
from trainer.calf.virtual_clock import VirtualClockShim


@dataclass(frozen=True)
class EnvSpec:
    """How one environment is built, augmented, clocked and scored."""

    name: str
    gym_id: str
    period_ms: float
    frame_stack: int
    action_history: int
    age_feature: bool
    recurrent: bool
    success_return: float | None  # None: success is a positive final reward

    def succeeded(self, episode_return: float, last_reward: float) -> bool:
        """Whether an episode with this return (and final reward) counts as a success."""
        if self.success_return is not None:
            return episode_return >= self.success_return
        return last_reward > 0

    def augmentation(self, scheduled: bool = False) -> dict[str, object]:
        """Keyword arguments for the shim's (and the policy server's) augmentation.

        Under an action schedule the actions due before the new one are part of the input
        (``trainer.calf.augment``), so the history of actions sent is left out.
        """
        return {"frame_stack": self.frame_stack,
                "action_history": 0 if scheduled else self.action_history,
                "age_feature": self.age_feature}


ENV_SPECS: dict[str, EnvSpec] = {
    "cartpole": EnvSpec("cartpole", "CartPole-v1", 20.0, 4, 12, True, False, 475.0),
    "doorkey": EnvSpec("doorkey", "MiniGrid-DoorKey-8x8-v0", 50.0, 1, 4, True, True, None),
    "doorkey-5x5": EnvSpec("doorkey-5x5", "MiniGrid-DoorKey-5x5-v0", 50.0, 1, 4, True, True,
                           None),
}


def env_spec(name: str) -> EnvSpec:
    """The spec for ``name``; ValueError naming the known environments otherwise."""
    if name not in ENV_SPECS:
        raise ValueError(f"env={name!r} is not one of {', '.join(ENV_SPECS)}")
    return ENV_SPECS[name]


class _FlatSymbolic(gym.ObservationWrapper):
    """MiniGrid's egocentric symbolic view as one flat float32 vector."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        image = env.observation_space["image"]
        n = int(np.prod(image.shape))
        self.observation_space = gym.spaces.Box(0.0, 255.0, (n,), np.float32)

    def observation(self, observation: dict) -> np.ndarray:
        return np.asarray(observation["image"], dtype=np.float32).ravel()


def make_base_env(spec: EnvSpec) -> gym.Env:
    """The unwrapped task: what runs on the edge device."""
    if spec.name.startswith("doorkey"):
        import minigrid  # noqa: F401  (registers the MiniGrid environments)

        return _FlatSymbolic(gym.make(spec.gym_id))
    return gym.make(spec.gym_id)


def make_env(spec: EnvSpec, edge: EdgeModel, seed: int | None = None,
             action_schedule_ms: float = 0.0, plan_length: int = 1) -> VirtualClockShim:
    """The task behind a virtual-clock shim with ``edge`` and the spec's augmentation.

    ``action_schedule_ms`` and ``plan_length``: how actions are delivered (see
    ``trainer.calf.virtual_clock``); the default is the newest-arrival rule.
    """
    return VirtualClockShim(make_base_env(spec), edge, period_ms=spec.period_ms, seed=seed,
                            action_schedule_ms=action_schedule_ms, plan_length=plan_length,
                            **spec.augmentation(scheduled=action_schedule_ms > 0))
