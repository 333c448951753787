"""The environments of the CALF experiments, behind the virtual-clock wrappers.

``ENV_SPECS`` fixes, per environment, the control period, the state augmentation the policy
sees (the same in every training regime and deployment mode, so regimes differ only in the
link they train on), and how success is judged:

- ``cartpole``: CartPole-v1 state observations, 20 ms period, a 4-frame stack of received
  observations, the last 12 actions sent (240 ms: beyond the Wi-Fi-degraded round trip's
  p95), and the observation's age; PPO with an MLP. Success is a return of at least 475.
- ``doorkey``: MiniGrid-DoorKey-8x8-v0 symbolic view (7x7x3 object/colour/state codes,
  flattened), 50 ms period, the last 4 actions sent and the age; RecurrentPPO with an LSTM.
  The thesis's five actions (turn left, turn right, forward, pick up, toggle: MiniGrid's
  drop and done do nothing useful here). Success is reaching the goal (a positive reward).
  Training draws its 12 environments from the 5x5, 6x6 and 8x8 maps in turn: the same view
  and actions, and the small maps' reachable goal teaches the key-door-goal sequence that
  random exploration of the 8x8 map alone does not find in a CPU's budget (800k steps on
  8x8 alone found no goal). Evaluation runs on the 8x8 map only. Its ``full`` mixture has a
  link without network in place of Ethernet-clean (``trainer.lab.calf.calf_training``). Evaluation
  samples its actions from the policy (``trainer.lab.calf.policy``).
- ``doorkey-5x5``: the same on MiniGrid-DoorKey-5x5-v0 alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from trainer.lab.calf.virtual_clock import virtual_clock
from trainer.library.net.models import EdgeModel

# Links the ``full`` regime's environments cycle through (``trainer.lab.calf.calf_training``): link
# presets, or "no-network" for none.
FULL_MIXTURE = ("wifi-degraded", "wifi-normal", "wifi-degraded", "ethernet-clean")
DOORKEY_MIXTURE = ("wifi-degraded", "wifi-normal", "wifi-degraded", "no-network")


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
    actions: tuple[int, ...] = ()  # the base task's actions the policy uses; () = all
    training_maps: tuple[str, ...] = ()  # gym ids training cycles through; () = gym_id
    n_envs: int = 8  # training's vectorised environments unless a run asks otherwise
    full_mixture: tuple[str, ...] = FULL_MIXTURE  # the links the ``full`` regime cycles
    eval_actions: str = "greedy"  # how evaluation picks actions (``trainer.lab.calf.policy``)


    def training_map(self, index: int) -> str:
        """The gym id training environment ``index`` runs on."""
        return self.training_maps[index % len(self.training_maps)] if self.training_maps \
            else self.gym_id

    def succeeded(self, episode_return: float, last_reward: float) -> bool:
        """Whether an episode with this return (and final reward) counts as a success."""
        if self.success_return is not None:
            return episode_return >= self.success_return
        return last_reward > 0

    def augmentation(self, scheduled: bool = False) -> dict[str, object]:
        """Keyword arguments for the augmentation wrappers (and the policy server's).

        Under an action schedule the actions due before the new one are part of the input
        (``trainer.lab.calf.augment``), so the history of actions sent is left out.
        """
        return {"frame_stack": self.frame_stack,
                "action_history": 0 if scheduled else self.action_history,
                "age_feature": self.age_feature}


# MiniGrid's turn left, turn right, forward, pick up, toggle
_DOORKEY_ACTIONS = (0, 1, 2, 3, 5)

ENV_SPECS: dict[str, EnvSpec] = {
    "cartpole": EnvSpec("cartpole", "CartPole-v1", 20.0, 4, 12, True, False, 475.0),
    "doorkey": EnvSpec("doorkey", "MiniGrid-DoorKey-8x8-v0", 50.0, 1, 4, True, True, None,
                       _DOORKEY_ACTIONS, ("MiniGrid-DoorKey-5x5-v0", "MiniGrid-DoorKey-6x6-v0",
                                          "MiniGrid-DoorKey-8x8-v0"),
                       n_envs=12,  # every map behind every link of the full mixture
                       full_mixture=DOORKEY_MIXTURE, eval_actions="sampled"),
    "doorkey-5x5": EnvSpec("doorkey-5x5", "MiniGrid-DoorKey-5x5-v0", 50.0, 1, 4, True, True,
                           None, _DOORKEY_ACTIONS, full_mixture=DOORKEY_MIXTURE,
                           eval_actions="sampled"),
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


class _ActionSubset(gym.ActionWrapper):
    """A discrete task restricted to some of its actions: action i is ``actions[i]``."""

    def __init__(self, env: gym.Env, actions: tuple[int, ...]) -> None:
        super().__init__(env)
        n = int(env.action_space.n)
        if not actions or any(not 0 <= a < n for a in actions):
            raise ValueError(f"actions={actions} must be a non-empty subset of range({n})")
        self._actions = np.asarray(actions, dtype=np.int64)
        self.action_space = gym.spaces.Discrete(len(actions))

    def action(self, action: int) -> int:
        return int(self._actions[int(action)])


def make_base_env(spec: EnvSpec, gym_id: str | None = None) -> gym.Env:
    """The unwrapped task (on ``gym_id``, default the spec's): what runs on the edge device."""
    gym_id = gym_id or spec.gym_id
    if spec.name.startswith("doorkey"):
        import minigrid  # noqa: F401  (registers the MiniGrid environments)

        env: gym.Env = _FlatSymbolic(gym.make(gym_id))
    else:
        env = gym.make(gym_id)
    return _ActionSubset(env, spec.actions) if spec.actions else env


def make_env(spec: EnvSpec, edge: EdgeModel, seed: int | None = None,
             action_schedule_ms: float = 0.0, plan_length: int = 1,
             gym_id: str | None = None) -> gym.Env:
    """The task behind ``edge`` in virtual time, with the spec's augmentation.

    ``action_schedule_ms`` and ``plan_length``: how actions are delivered (see
    ``trainer.lab.calf.virtual_clock``); the default is the newest-arrival rule. ``gym_id``: the
    map to run (training's, ``EnvSpec.training_map``); default the spec's evaluation task.
    """
    return virtual_clock(make_base_env(spec, gym_id), edge, period_ms=spec.period_ms, seed=seed,
                         action_schedule_ms=action_schedule_ms, plan_length=plan_length,
                         **spec.augmentation(scheduled=action_schedule_ms > 0))


def calf_task_ids() -> dict[str, str]:
    """`pinfactory calf`'s environments: short name -> Gymnasium id."""
    return {name: spec.gym_id for name, spec in ENV_SPECS.items()}


def calf_env(name: str, field: str = "--env") -> str:
    """The `ENV_SPECS` name that ``name`` means: a short name, a Gymnasium id, or a pixel
    task's short name for the same id (`trainer.library.task_names`)."""
    from trainer.library.task_names import pixel_tasks, resolve

    return resolve(name, calf_task_ids(), field, others=pixel_tasks())
