"""Teacher rollouts: the dataset D = {(o_t, a_t, r_t)} every later stage reads.

Saved as ``rollouts.npz``: ``obs`` uint8 (N, 7, 7, 3), ``actions`` int64 (N,), ``rewards``
float32 (N,), ``episode`` int32 (N,) and ``t`` int32 (N,) (step within its episode),
``teacher_logp`` float32 (N, A) and ``hidden`` float32 (N, 64) (the teacher's features), and per
episode ``ep_return`` float32 and ``ep_success`` bool. The teacher samples its actions.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from trainer.lab.synthesis.grid_envs import make_env
from trainer.lab.synthesis.teacher import Teacher


def collect(teacher: Teacher, env_id: str, steps: int, seed: int,
            act: Callable[[np.ndarray], int] | None = None) -> dict[str, np.ndarray]:
    """Whole teacher episodes until at least ``steps`` steps (episode seeds seed, seed+1, ...).

    ``act`` replaces the teacher's sampling (e.g. a masked teacher); obs are what it saw.
    """
    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    act = act or (lambda o: teacher.act(o, rng))
    obs_l, act_l, rew_l, ep_l, t_l, ep_ret, ep_ok = [], [], [], [], [], [], []
    ep = 0
    try:
        while len(obs_l) < steps:
            obs, _ = env.reset(seed=seed + ep)
            done, t, total = False, 0, 0.0
            while not done:
                a = act(obs)
                obs_l.append(obs)
                act_l.append(a)
                ep_l.append(ep)
                t_l.append(t)
                obs, r, term, trunc, _ = env.step(a)
                rew_l.append(r)
                total += float(r)
                t += 1
                done = term or trunc
            ep_ret.append(total)
            ep_ok.append(total > 0)
            ep += 1
    finally:
        env.close()
    data = {"obs": np.asarray(obs_l, np.uint8), "actions": np.asarray(act_l, np.int64),
            "rewards": np.asarray(rew_l, np.float32), "episode": np.asarray(ep_l, np.int32),
            "t": np.asarray(t_l, np.int32), "ep_return": np.asarray(ep_ret, np.float32),
            "ep_success": np.asarray(ep_ok, bool)}
    logp, hidden = teacher.batch(data["obs"])
    data["teacher_logp"] = logp.astype(np.float32)
    data["hidden"] = hidden.astype(np.float32)
    return data


def save(data: dict[str, np.ndarray], path: Path) -> None:
    """Write a rollout dataset (npz, no pickles)."""
    np.savez_compressed(path, **data)


def load(path: Path) -> dict[str, np.ndarray]:
    """Read a rollout dataset written by ``save``."""
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def discounted_returns(rewards: list[float] | np.ndarray, gamma: float) -> np.ndarray:
    """One episode's discounted return from every step: G_t = r_t + gamma * G_{t+1}."""
    g, back = 0.0, []
    for r in reversed(list(rewards)):
        g = float(r) + gamma * g
        back.append(g)
    return np.asarray(back[::-1], np.float32)


def returns_to_go(rewards: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """Per frame of recorded whole episodes (in order), the discounted return from it on."""
    out = np.empty(len(rewards), np.float32)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(rewards)], strict=True):
        out[a:b] = discounted_returns(rewards[a:b], gamma)
    return out
