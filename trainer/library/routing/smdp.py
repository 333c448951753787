"""The router over frozen units as a Gymnasium environment (a semi-MDP).

One ``step(i)`` is one call: unit ``i`` acts for ``horizon`` environment steps (fewer if the
episode ends). The reward is the call's discounted return ``sum_j gamma^j r_j``; ``info``
carries ``dt`` (the call's duration, for gamma^dt discounting by algorithms that support it)
and the call's undiscounted return. Any SB3 algorithm can train the router on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym

from trainer.library.graph.decision import Context
from trainer.library.graph.units import Unit


class RouterEnv(gym.Env):
    """Choose one of ``units`` (frozen, acting only) per call of ``horizon`` steps."""

    metadata = {"render_modes": []}

    def __init__(self, env: gym.Env, units: Sequence[Unit], horizon: int, *,
                 gamma: float = 0.99, switch_coef: float = 0.0) -> None:
        if horizon < 1:
            raise ValueError(f"horizon={horizon} is below the limit 1")
        if not units:
            raise ValueError("units is empty: the router needs at least one unit")
        self.env = env
        self.units = list(units)
        self.horizon = horizon
        self.gamma = gamma
        self.switch_coef = switch_coef
        self.observation_space = env.observation_space
        self.action_space = gym.spaces.Discrete(len(self.units))
        self._obs: Any = None
        self._prev: int | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._obs, info = self.env.reset(seed=seed, options=options)
        self._prev, self._t = None, 0
        return self._obs, info

    def step(self, action: Any):
        i = int(action)
        if not 0 <= i < len(self.units):
            raise ValueError(f"action={i} is outside 0..{len(self.units) - 1}")
        unit = self.units[i]
        reward, raw, term, trunc, info, dt = 0.0, 0.0, False, False, {}, 0
        while dt < self.horizon and not (term or trunc):
            ctx = Context(unit=unit.name, step=self._t, k=dt, depth=1, caller="router",
                          successors=(), can_return=False, can_delegate=False)
            decision = unit.decide(self._obs, ctx)
            if decision.kind != "act":
                raise ValueError(f"unit {unit.name!r} emitted {decision.kind}; units under "
                                 "RouterEnv may only act")
            self._obs, r, term, trunc, info = self.env.step(decision.action)
            reward += self.gamma ** dt * float(r)
            raw += float(r)
            dt += 1
            self._t += 1
        if self._prev is not None and i != self._prev:
            reward -= self.switch_coef
        self._prev = i
        return self._obs, reward, term, trunc, {**info, "dt": dt, "call_return": raw}

    def close(self) -> None:
        self.env.close()
