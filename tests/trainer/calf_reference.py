"""Seeded reference rollouts of the virtual-clock stack, for comparing implementations.

``record`` runs a fixed, seeded action sequence through a shim and returns its observations,
rewards, flags and ``info["calf"]`` counters as arrays. ``CASES`` covers every option: frame
stack, action history, age, schedules, plans, Box and Discrete actions, burst loss and a full
transmit queue. ``tests/trainer/data/calf_shim_reference.npz`` holds these arrays as produced by
the single-wrapper shim the composed wrappers replaced; regenerate it only on purpose, with
``.venv/bin/python -m tests.trainer.calf_reference``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from trainer.library.net import (
    Bandwidth,
    BernoulliLoss,
    EdgeModel,
    GilbertElliott,
    LinkModel,
    NormalDelay,
    UniformJitter,
    preset,
    regime,
)

REFERENCE = Path(__file__).parent / "data" / "calf_shim_reference.npz"
CALF_KEYS = ("obs_tick", "obs_age_ms", "act_age_ms", "act_entry", "obs_lost", "obs_dropped",
             "obs_stale", "act_lost", "act_dropped", "act_stale", "act_late")

_BURSTY = EdgeModel(
    uplink=LinkModel(UniformJitter(30.0, 25.0), GilbertElliott(0.1, 0.3, 0.0, 0.8),
                     Bandwidth(6000.0, 2)),
    downlink=LinkModel(NormalDelay(15.0, 10.0), BernoulliLoss(0.1)),
)

# name: (gym id, edge, shim options, steps, seed)
CASES: dict[str, tuple[str, EdgeModel, dict[str, Any], int, int]] = {
    "cartpole-degraded-augmented": (
        "CartPole-v1", preset("wifi-degraded"),
        {"frame_stack": 4, "action_history": 12, "age_feature": True}, 400, 5),
    "cartpole-scheduled-plans": (
        "CartPole-v1", preset("wifi-degraded"),
        {"frame_stack": 4, "age_feature": True, "action_schedule_ms": 60.0, "plan_length": 4},
        400, 6),
    "cartpole-raw-stochastic": ("CartPole-v1", regime("stochastic"), {}, 300, 7),
    "pendulum-plans-history": (
        "Pendulum-v1", preset("wifi-normal"),
        {"frame_stack": 2, "action_history": 3, "age_feature": True,
         "action_schedule_ms": 40.0, "plan_length": 2}, 250, 8),
    "cartpole-bursty-queue": (
        "CartPole-v1", _BURSTY, {"frame_stack": 3, "action_history": 2}, 300, 9),
    "cartpole-schedule-raw": (
        "CartPole-v1", regime("delay-only"), {"action_schedule_ms": 40.0, "default_action": 1},
        300, 10),
}


def _action(space: spaces.Space, rng: np.random.Generator) -> Any:
    if isinstance(space, spaces.Discrete):
        return int(space.start + rng.integers(space.n))
    if isinstance(space, spaces.MultiDiscrete):
        return (space.start + rng.integers(space.nvec)).astype(space.dtype)
    return rng.uniform(space.low, space.high).astype(space.dtype)


def _calf_row(calf: dict[str, Any]) -> list[float]:
    return [np.nan if calf[k] is None else float(calf[k]) for k in CALF_KEYS]


def record(make: Callable[..., gym.Env], name: str) -> dict[str, np.ndarray]:
    """Roll case ``name`` through ``make(env, edge, **options)``; arrays keyed ``name/...``."""
    gym_id, edge, options, steps, seed = CASES[name]
    env = make(gym.make(gym_id), edge, **options)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    rows = [(obs, np.nan, -1, -1, info["calf"])]
    for i in range(steps):
        obs, reward, term, trunc, info = env.step(_action(env.action_space, rng))
        rows.append((obs, float(reward), int(term), int(trunc), info["calf"]))
        if term or trunc or i == steps // 2:
            obs, info = env.reset(seed=seed + 1 if i == steps // 2 else None)
            rows.append((obs, np.nan, -1, -1, info["calf"]))
    env.close()
    return {
        f"{name}/obs": np.array([np.asarray(r[0], dtype=np.float64).ravel() for r in rows]),
        f"{name}/reward": np.array([r[1] for r in rows]),
        f"{name}/flags": np.array([(r[2], r[3]) for r in rows], dtype=np.int8),
        f"{name}/calf": np.array([_calf_row(r[4]) for r in rows]),
        f"{name}/space": np.concatenate([env.observation_space.low.ravel(),
                                         env.observation_space.high.ravel()]).astype(np.float64),
    }


def record_all(make: Callable[..., gym.Env]) -> dict[str, np.ndarray]:
    """Every case of ``CASES``."""
    out: dict[str, np.ndarray] = {}
    for name in CASES:
        out |= record(make, name)
    return out


if __name__ == "__main__":
    from trainer.lab.calf.virtual_clock import virtual_clock

    np.savez_compressed(REFERENCE, **record_all(virtual_clock))
    print(f"wrote {REFERENCE}")
