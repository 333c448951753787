"""State augmentation for delayed control: received-frame stack, actions in flight, age.

The augmented observation is one flat float32 vector, in this order:

- the last ``frame_stack`` *received* observations, oldest first (every non-stale arrival is
  pushed, so a burst of arrivals fills the stack with consecutive frames; after reset the
  stack holds copies of the initial observation);
- the last ``action_history`` actions *sent* by the policy, oldest first: one-hot for
  Discrete, the flattened action for Box; zeros stand for "none sent yet";
- with an action schedule of ``L`` periods (``schedule_ticks``; see
  ``trainer.calf.virtual_clock``), the actions the policy sent for the ``L`` environment ticks
  from the returned observation's tick on, oldest first, encoded as above: the actions that
  will have been applied between the state it sees and the tick its new action lands on;
- optionally the returned observation's age, in control periods.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces


class Augmenter:
    """Builds the augmented observation vector and its space."""

    def __init__(
        self,
        obs_space: spaces.Space,
        act_space: spaces.Space,
        frame_stack: int,
        action_history: int,
        age_feature: bool,
        period_ms: float,
        schedule_ticks: int = 0,
    ) -> None:
        if frame_stack < 1:
            raise ValueError(f"frame_stack={frame_stack!r} is outside the allowed range [1, inf)")
        if action_history < 0:
            raise ValueError(
                f"action_history={action_history!r} is outside the allowed range [0, inf)"
            )
        if schedule_ticks < 0:
            raise ValueError(
                f"schedule_ticks={schedule_ticks!r} is outside the allowed range [0, inf)"
            )
        if not isinstance(obs_space, spaces.Box):
            raise ValueError(f"state augmentation needs a Box observation space, got {obs_space}")
        self._k = frame_stack
        self._m = action_history
        self._age = age_feature
        self._period = period_ms
        self._schedule = schedule_ticks
        self._discrete: tuple[int, np.ndarray] | None = None

        lows = [np.tile(obs_space.low.ravel().astype(np.float32), frame_stack)]
        highs = [np.tile(obs_space.high.ravel().astype(np.float32), frame_stack)]
        if action_history or schedule_ticks:
            if isinstance(act_space, spaces.Discrete):
                n = int(act_space.n)
                self._discrete = (int(act_space.start), np.eye(n, dtype=np.float32))
                a_low, a_high = np.zeros(n, np.float32), np.ones(n, np.float32)
            elif isinstance(act_space, spaces.Box):
                a_low = act_space.low.ravel().astype(np.float32)
                a_high = act_space.high.ravel().astype(np.float32)
            else:
                raise ValueError(f"action history supports Discrete and Box, got {act_space}")
            # zeros mean "none sent yet", so the bounds must admit them
            n_actions = action_history + schedule_ticks
            lows.append(np.tile(np.minimum(a_low, 0), n_actions))
            highs.append(np.tile(np.maximum(a_high, 0), n_actions))
            self._no_action = np.zeros(a_low.shape, np.float32)
        if age_feature:
            lows.append(np.zeros(1, np.float32))
            highs.append(np.full(1, np.inf, np.float32))
        # Actions sent per environment tick they are scheduled for (schedule mode only).
        self._by_tick: dict[int, np.ndarray] = {}
        self.space = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)
        self._frames: deque[np.ndarray] = deque(maxlen=frame_stack)
        self._actions: deque[np.ndarray] = deque(maxlen=max(action_history, 1))

    def reset(self, obs: Any) -> None:
        """Start an episode from the initial observation."""
        first = np.array(obs, dtype=np.float32).ravel()
        self._frames.extend([first] * self._k)
        if self._m:
            self._actions.extend([self._no_action] * self._m)
        self._by_tick.clear()

    def receive(self, obs: Any) -> None:
        """An observation arrived (newer than any before it)."""
        self._frames.append(np.array(obs, dtype=np.float32).ravel())

    def _encode(self, action: Any) -> np.ndarray:
        if self._discrete is not None:
            start, eye = self._discrete
            return eye[int(action) - start]
        return np.array(action, dtype=np.float32).ravel()

    def sent(self, entries: Sequence[Any], first_tick: int = 0) -> None:
        """The policy sent actions ``entries`` for consecutive ticks from ``first_tick`` (one
        action, or a plan's; see ``trainer.calf.virtual_clock.plan_entries``)."""
        if not (self._m or self._schedule):
            return
        vecs = [self._encode(a) for a in entries]
        if self._m:
            self._actions.append(vecs[0])
        if self._schedule:
            for i, vec in enumerate(vecs):
                self._by_tick[first_tick + i] = vec
            if len(self._by_tick) > 4 * (self._schedule + len(vecs)):
                for tick in [t for t in self._by_tick if t < first_tick - self._schedule]:
                    del self._by_tick[tick]

    def observe(self, age_ms: float, obs_seq: int = 0) -> np.ndarray:
        """The augmented observation for the current step (``obs_seq``: its tick)."""
        parts = list(self._frames)
        if self._m:
            parts.extend(self._actions)
        if self._schedule:
            none = self._no_action
            parts.extend(self._by_tick.get(obs_seq + i, none) for i in range(self._schedule))
        if self._age:
            parts.append(np.array([age_ms / self._period], dtype=np.float32))
        return np.concatenate(parts)
