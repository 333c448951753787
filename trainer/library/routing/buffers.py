"""Unit-local step buffers and the router's call-level buffer (thesis section 5.3.4)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from trainer.library.routing.ppo import Batch, gae


@dataclass
class StepBuffer:
    """One unit's environment transitions, in the order the unit took them.

    Transitions of one invocation are consecutive; ``seg_end`` marks an invocation's last
    transition, bootstrapped from the unit's value of the state it handed back (``next_obs``).
    """

    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    logp: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    dones: list[bool] = field(default_factory=list)
    seg_end: list[bool] = field(default_factory=list)
    next_obs: dict[int, np.ndarray] = field(default_factory=dict)

    def add(self, obs: np.ndarray, action: int, logp: float, value: float) -> None:
        """Open a transition (its reward arrives with ``reward``)."""
        self.obs.append(obs)
        self.actions.append(action)
        self.logp.append(logp)
        self.values.append(value)
        self.rewards.append(0.0)
        self.dones.append(False)
        self.seg_end.append(False)

    def reward(self, r: float, done: bool) -> None:
        """Reward and termination of the latest transition."""
        self.rewards[-1] += r
        self.dones[-1] = done
        if done:
            self.seg_end[-1] = True

    def end_segment(self, next_obs: np.ndarray | None) -> None:
        """The current invocation ended (not by termination) at ``next_obs``."""
        if self.obs and not self.seg_end[-1]:
            self.seg_end[-1] = True
            if next_obs is not None:
                self.next_obs[len(self.obs) - 1] = next_obs

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, value_fn: Any, gamma: float, lam: float, to_tensor: Any) -> Batch:
        """Advantages by GAE within invocations; ``value_fn(obs_batch) -> values``."""
        n = len(self)
        next_values = np.zeros(n)
        if self.next_obs:
            idx = sorted(self.next_obs)
            next_values[idx] = value_fn(np.stack([self.next_obs[i] for i in idx]))
        values = np.asarray(self.values)
        adv, ret = gae(np.asarray(self.rewards), values, next_values, np.asarray(self.dones),
                       np.asarray(self.seg_end), gamma, lam)
        return _to_batch(self.obs, self.actions, self.logp, adv, ret, to_tensor)


@dataclass
class CallBuffer:
    """Call-level transitions (s_call, i, r_call, done, s_return, dt) for the router."""

    obs: list[np.ndarray] = field(default_factory=list)
    choices: list[int] = field(default_factory=list)
    logp: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    dt: list[int] = field(default_factory=list)
    dones: list[bool] = field(default_factory=list)
    returns_to: dict[int, np.ndarray] = field(default_factory=dict)
    cuts: list[int] = field(default_factory=list)
    open: bool = False

    def start(self, obs: np.ndarray, choice: int, logp: float, value: float,
              bonus: float = 0.0) -> None:
        """A new call at ``obs`` (``bonus``: reward shaping, e.g. a switching penalty)."""
        self.obs.append(obs)
        self.choices.append(choice)
        self.logp.append(logp)
        self.values.append(value)
        self.rewards.append(bonus)
        self.dt.append(0)
        self.dones.append(False)
        self.open = True

    def reward(self, r: float, gamma: float) -> None:
        """One environment step's reward, discounted within the open call (if any)."""
        if not self.open:
            return
        self.rewards[-1] += gamma ** self.dt[-1] * r
        self.dt[-1] += 1

    def finish(self, s_return: np.ndarray | None, done: bool, *, cut: bool = False) -> None:
        """Close the open call.

        ``done``: the episode terminated. ``cut``: the chain of calls breaks here (truncation or
        the end of a rollout), so the call bootstraps from its own ``s_return`` rather than
        from the next call's value.
        """
        if not self.open:
            return
        self.dones[-1] = done
        if cut and not done and s_return is not None:
            self.returns_to[len(self.obs) - 1] = s_return
        if cut or done:
            self.cuts.append(len(self.obs) - 1)
        self.open = False

    def __len__(self) -> int:
        return len(self.choices)

    def batch(self, value_fn: Any, gamma: float, lam: float, to_tensor: Any) -> Batch:
        """SMDP advantages with gamma^dt; consecutive calls chain unless cut or done."""
        n = len(self)
        values = np.asarray(self.values)
        next_values = np.zeros(n)
        seg_end = np.zeros(n, dtype=bool)
        seg_end[self.cuts] = True
        seg_end[-1] = True
        if self.returns_to:
            idx = sorted(self.returns_to)
            next_values[idx] = value_fn(np.stack([self.returns_to[i] for i in idx]))
        dt = np.maximum(1, np.asarray(self.dt))
        adv, ret = gae(np.asarray(self.rewards), values, next_values, np.asarray(self.dones),
                       seg_end, gamma, lam, dt=dt)
        return _to_batch(self.obs, self.choices, self.logp, adv, ret, to_tensor)


def _to_batch(obs: list, actions: list, logp: list, adv: np.ndarray, ret: np.ndarray,
              to_tensor: Any) -> Batch:
    return Batch(to_tensor(np.stack(obs)), torch.as_tensor(actions, dtype=torch.int64),
                 torch.as_tensor(logp, dtype=torch.float32),
                 torch.as_tensor(adv, dtype=torch.float32),
                 torch.as_tensor(ret, dtype=torch.float32))
