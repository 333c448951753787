"""Task state recipes: how each task's true state is read off its environment, and the
teacher that acts on it (`STATE_TEACHERS`).

Distillation (`trainer.lab.distillation.state_distill`) trains its teachers from these recipes and
the privileged critic (`trainer.lab.distillation.privileged_critic`) feeds the same state to its
critic; both import them from here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trainer.lab.distillation.grid_teacher import minigrid_state


def cartpole_state(env: Any) -> np.ndarray:
    """CartPole's observation is its state: (x, x_dot, theta, theta_dot)."""
    return np.asarray(env.state, dtype=np.float32)


def pendulum_state(env: Any) -> np.ndarray:
    """Pendulum's state (theta, theta_dot) as its observation (cos, sin, theta_dot)."""
    theta, theta_dot = env.state
    return np.array([np.cos(theta), np.sin(theta), theta_dot], dtype=np.float32)


def mujoco_state(env: Any) -> np.ndarray:
    """A MuJoCo task's state observation (qpos without the x position, qvel), as its state
    environment returns it."""
    return np.asarray(env._get_obs(), dtype=np.float32)


@dataclass(frozen=True)
class StateTeacher:
    """How to train a teacher on one task's state environment.

    `state` maps the unwrapped environment to the state observation the teacher acts on; it
    equals what the state environment itself returns, so the teacher trains on that. `algo`
    is an SB3 algorithm, ``"linear"`` (`trainer.lab.distillation.linear_teacher`, `kwargs` its
    noise) or ``"planner"`` (`trainer.lab.distillation.grid_teacher`: acts from the environment's
    full grid, which is also what `state` gives the probe).
    """

    env_id: str
    state: Callable[[Any], np.ndarray]
    algo: str
    target: float  # deterministic mean return at which teacher training stops
    chunk: int  # steps between evaluations
    n_envs: int = 1
    kwargs: dict[str, Any] = field(default_factory=dict)

    def make_env(self) -> Any:
        """The state environment (MiniGrid's ids registered first)."""
        import gymnasium as gym

        if self.env_id.startswith("MiniGrid"):
            import minigrid  # noqa: F401  (registers the MiniGrid ids)
        return gym.make(self.env_id)

    def state_size(self) -> int:
        """The length of the `state` vector (read off a freshly reset state environment)."""
        env = self.make_env()
        try:
            env.reset(seed=0)
            return len(self.state(env.unwrapped))
        finally:
            env.close()


STATE_TEACHERS = {
    # a linear controller that balances all 500 steps even with Gaussian noise of std (0.03 m,
    # 0.3 m/s, 0.03 rad, 0.3 rad/s) on what it sees; its students played best (docs/
    # benchmarks.md). Without "gains", random search finds gains under "noise" instead.
    "cartpole": StateTeacher("CartPole-v1", cartpole_state, "linear", 500.0, 0,
                             kwargs=dict(gains=(0.05, 0.2, 1.0, 0.3),
                                         noise=(0.06, 0.6, 0.06, 0.6))),
    # SAC passes -160 on the state in about 6,000 steps: a teacher with headroom above the
    # thesis's final pixel return (-192), which its students then reach (docs/benchmarks.md)
    "pendulum": StateTeacher("Pendulum-v1", pendulum_state, "sac", -160.0, 2_000,
                             kwargs=dict(learning_starts=1000)),
    # the thesis's final pixel returns (Tables 7.2, 7.3) as targets; SAC learns both from the
    # state in a few hundred thousand steps, far more than the bench here affords
    "walker2d": StateTeacher("Walker2d-v5", mujoco_state, "sac", 3360.0, 5_000,
                             kwargs=dict(learning_starts=1000)),
    "hopper": StateTeacher("Hopper-v5", mujoco_state, "sac", 2360.0, 5_000,
                           kwargs=dict(learning_starts=1000)),
    "minigrid-empty": StateTeacher("MiniGrid-Empty-8x8-v0", minigrid_state, "planner", 0.0, 0),
    "minigrid-doorkey": StateTeacher("MiniGrid-DoorKey-8x8-v0", minigrid_state, "planner", 0.0,
                                     0),
}
