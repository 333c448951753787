"""State augmentation for delayed control: received-frame stack, actions in flight, age.

The augmented observation is one flat float32 vector, in this order:

- the last ``frame_stack`` *received* observations, oldest first (every non-stale arrival is
  pushed, so a burst of arrivals fills the stack with consecutive frames; after reset the
  stack holds copies of the initial observation);
- the last ``action_history`` actions *sent* by the policy, oldest first: one-hot for
  Discrete, the flattened action for Box; zeros stand for "none sent yet";
- with an action schedule of ``L`` periods (``schedule_ticks``; see
  ``trainer.lab.calf.virtual_clock``), the actions the policy sent for the ``L`` environment ticks
  from the returned observation's tick on, oldest first, encoded as above: the actions that
  will have been applied between the state it sees and the tick its new action lands on;
- optionally the returned observation's age, in control periods.

Each part is one buffer here (``FrameBuffer``, ``SentActions``, ``ScheduledBuffer``,
``age_part``), used two ways: as Gymnasium wrappers over ``NetworkDelay``, one concern each
(``FrameStack``, ``ActionHistory``, ``ScheduledActions``, ``ObservationAge``; each appends its
part to the flattened observation of the wrapper inside it, and reads what crossed the link
from ``info["net"]`` and ``info["calf"]``), and together as ``Augmenter``, which a policy
server builds the same vector with from the packets it receives. ``FrameBuffer`` and
``FrameStack`` are the pixel tasks' own (``trainer.library.pixel_envs``; ``FrameStack(env, k,
flat=True)``).
"""

from __future__ import annotations

from abc import abstractmethod
from collections import deque
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from trainer.library.pixel_envs import FrameBuffer, FrameStack

__all__ = ["ActionCode", "ActionHistory", "Augmenter", "FrameBuffer", "FrameStack",
           "ObservationAge", "ScheduledActions", "ScheduledBuffer", "SentActions", "age_part"]


def _box(obs_space: spaces.Space) -> spaces.Box:
    if not isinstance(obs_space, spaces.Box):
        raise ValueError(f"state augmentation needs a Box observation space, got {obs_space}")
    return obs_space


def _view(obs: Any) -> np.ndarray:
    """Flat float32, without a copy where it already is (to concatenate at once)."""
    return np.asarray(obs, dtype=np.float32).ravel()


class ActionCode:
    """Actions of one space as float32 vectors: one-hot for Discrete, flattened for Box."""

    def __init__(self, act_space: spaces.Space) -> None:
        self._discrete: tuple[int, np.ndarray] | None = None
        if isinstance(act_space, spaces.Discrete):
            n = int(act_space.n)
            self._discrete = (int(act_space.start), np.eye(n, dtype=np.float32))
            low, high = np.zeros(n, np.float32), np.ones(n, np.float32)
        elif isinstance(act_space, spaces.Box):
            low = act_space.low.ravel().astype(np.float32)
            high = act_space.high.ravel().astype(np.float32)
        else:
            raise ValueError(f"action history supports Discrete and Box, got {act_space}")
        # zeros mean "none sent yet", so the bounds must admit them
        self.low, self.high = np.minimum(low, 0), np.maximum(high, 0)
        self.none = np.zeros(low.shape, np.float32)

    def encode(self, action: Any) -> np.ndarray:
        if self._discrete is not None:
            start, eye = self._discrete
            return eye[int(action) - start]
        return np.array(action, dtype=np.float32).ravel()


class SentActions:
    """The last ``length`` actions sent (a plan's first entry), oldest first."""

    def __init__(self, code: ActionCode, length: int) -> None:
        if length < 0:
            raise ValueError(f"action_history={length!r} is outside the allowed range [0, inf)")
        self._code, self._m = code, length
        self.low, self.high = np.tile(code.low, length), np.tile(code.high, length)
        self._actions: deque[np.ndarray] = deque(maxlen=max(length, 1))

    def reset(self) -> None:
        if self._m:
            self._actions.extend([self._code.none] * self._m)

    def sent(self, vecs: Sequence[np.ndarray]) -> None:
        if self._m:
            self._actions.append(vecs[0])

    def parts(self) -> list[np.ndarray]:
        return list(self._actions) if self._m else []


class ScheduledBuffer:
    """Actions sent per tick they are scheduled for; the ``ticks`` from an observation's on."""

    def __init__(self, code: ActionCode, ticks: int) -> None:
        if ticks < 0:
            raise ValueError(f"schedule_ticks={ticks!r} is outside the allowed range [0, inf)")
        self._code, self._schedule = code, ticks
        self.low, self.high = np.tile(code.low, ticks), np.tile(code.high, ticks)
        self._by_tick: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        self._by_tick.clear()

    def sent(self, vecs: Sequence[np.ndarray], first_tick: int) -> None:
        if not self._schedule:
            return
        for i, vec in enumerate(vecs):
            self._by_tick[first_tick + i] = vec
        if len(self._by_tick) > 4 * (self._schedule + len(vecs)):
            for tick in [t for t in self._by_tick if t < first_tick - self._schedule]:
                del self._by_tick[tick]

    def parts(self, obs_seq: int) -> list[np.ndarray]:
        none = self._code.none
        return [self._by_tick.get(obs_seq + i, none) for i in range(self._schedule)]


def age_part(age_ms: float, period_ms: float) -> np.ndarray:
    """The age feature: ``age_ms`` in control periods."""
    return np.array([age_ms / period_ms], dtype=np.float32)


_AGE_LOW, _AGE_HIGH = np.zeros(1, np.float32), np.full(1, np.inf, np.float32)


class Augmenter:
    """Builds the augmented observation vector and its space from all parts at once."""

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
        self._frames = FrameBuffer(obs_space, frame_stack)
        if action_history < 0:
            raise ValueError(
                f"action_history={action_history!r} is outside the allowed range [0, inf)"
            )
        if schedule_ticks < 0:
            raise ValueError(
                f"schedule_ticks={schedule_ticks!r} is outside the allowed range [0, inf)"
            )
        self._code = ActionCode(act_space) if action_history or schedule_ticks else None
        self._actions = self._scheduled = None
        lows, highs = [self._frames.low], [self._frames.high]
        if self._code is not None:
            self._actions = SentActions(self._code, action_history)
            self._scheduled = ScheduledBuffer(self._code, schedule_ticks)
            lows += [self._actions.low, self._scheduled.low]
            highs += [self._actions.high, self._scheduled.high]
        self._age = age_feature
        self._period = period_ms
        if age_feature:
            lows.append(_AGE_LOW)
            highs.append(_AGE_HIGH)
        self.space = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)

    def reset(self, obs: Any) -> None:
        """Start an episode from the initial observation."""
        self._frames.reset(obs)
        if self._actions is not None and self._scheduled is not None:
            self._actions.reset()
            self._scheduled.reset()

    def receive(self, obs: Any) -> None:
        """An observation arrived (newer than any before it)."""
        self._frames.receive(obs)

    def sent(self, entries: Sequence[Any], first_tick: int = 0) -> None:
        """The policy sent actions ``entries`` for consecutive ticks from ``first_tick`` (one
        action, or a plan's; see ``trainer.lab.calf.virtual_clock.plan_entries``)."""
        if self._code is None or self._actions is None or self._scheduled is None:
            return
        vecs = [self._code.encode(a) for a in entries]
        self._actions.sent(vecs)
        self._scheduled.sent(vecs, first_tick)

    def observe(self, age_ms: float, obs_seq: int = 0) -> np.ndarray:
        """The augmented observation for the current step (``obs_seq``: its tick)."""
        parts = self._frames.parts()
        if self._actions is not None and self._scheduled is not None:
            parts += self._actions.parts() + self._scheduled.parts(obs_seq)
        if self._age:
            parts.append(age_part(age_ms, self._period))
        return np.concatenate(parts)


# ------------------------------------------------------------------------ the wrappers


def _link_info(info: dict[str, Any]) -> dict[str, Any]:
    return info.get("net", {})


class _Appending(gym.Wrapper):
    """Appends a part to the flattened float32 observation of the wrapper inside."""

    def __init__(self, env: gym.Env, low: np.ndarray, high: np.ndarray) -> None:
        gym.Wrapper.__init__(self, env)
        box = _box(env.observation_space)
        self.observation_space = spaces.Box(
            np.concatenate([box.low.ravel().astype(np.float32), low]),
            np.concatenate([box.high.ravel().astype(np.float32), high]), dtype=np.float32)

    @abstractmethod
    def _started(self, info: dict[str, Any]) -> list[np.ndarray]:
        """The parts appended to the first observation of an episode."""

    @abstractmethod
    def _stepped(self, action: Any, info: dict[str, Any]) -> list[np.ndarray]:
        """The parts appended to the observation after `action`."""

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return np.concatenate([_view(obs), *self._started(info)]), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        out = np.concatenate([_view(obs), *self._stepped(action, info)])
        return out, reward, terminated, truncated, info


def _sent_entries(action: Any, info: dict[str, Any]) -> tuple[int, Sequence[Any]] | None:
    """What was sent this step: the link's record, or on a plain environment the action."""
    net = _link_info(info)
    return net["sent"] if "sent" in net else (0, (action,))


class ActionHistory(_Appending, gym.utils.RecordConstructorArgs):
    """Appends the last ``length`` actions sent (``entry_space``: one action, default the
    environment's action space; of a plan, its first entry), oldest first, zeros for none."""

    def __init__(self, env: gym.Env, length: int,
                 entry_space: spaces.Space | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, length=length, entry_space=entry_space)
        self._code = ActionCode(entry_space if entry_space is not None else env.action_space)
        self._actions = SentActions(self._code, length)
        _Appending.__init__(self, env, self._actions.low, self._actions.high)

    def _started(self, info: dict[str, Any]) -> list[np.ndarray]:
        self._actions.reset()
        return self._actions.parts()

    def _stepped(self, action: Any, info: dict[str, Any]) -> list[np.ndarray]:
        sent = _sent_entries(action, info)
        if sent is not None:
            self._actions.sent([self._code.encode(a) for a in sent[1]])
        return self._actions.parts()


class ScheduledActions(_Appending, gym.utils.RecordConstructorArgs):
    """Appends the actions sent for the ``ticks`` ticks from the returned observation's tick
    on (``info["calf"]["obs_tick"]``): under an action schedule of that many periods, the
    actions that act before the policy's new one lands."""

    def __init__(self, env: gym.Env, ticks: int,
                 entry_space: spaces.Space | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, ticks=ticks, entry_space=entry_space)
        try:
            env.get_wrapper_attr("schedule_ticks")
        except AttributeError:
            raise ValueError("ScheduledActions needs a NetworkDelay inside it (it reads the "
                             "link's observation ticks)") from None
        self._code = ActionCode(entry_space if entry_space is not None else env.action_space)
        self._scheduled = ScheduledBuffer(self._code, ticks)
        _Appending.__init__(self, env, self._scheduled.low, self._scheduled.high)

    def _started(self, info: dict[str, Any]) -> list[np.ndarray]:
        self._scheduled.reset()
        return self._scheduled.parts(0)

    def _stepped(self, action: Any, info: dict[str, Any]) -> list[np.ndarray]:
        sent = _sent_entries(action, info)
        if sent is not None:
            first_tick, entries = sent
            self._scheduled.sent([self._code.encode(a) for a in entries], first_tick)
        return self._scheduled.parts(info["calf"]["obs_tick"])


class ObservationAge(_Appending, gym.utils.RecordConstructorArgs):
    """Appends the returned observation's age (``info["calf"]["obs_age_ms"]``, 0 without a
    link) in control periods of ``period_ms``."""

    def __init__(self, env: gym.Env, period_ms: float) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, period_ms=period_ms)
        if not period_ms > 0:
            raise ValueError(f"period_ms={period_ms!r} is outside the allowed range (0, inf)")
        self._period = float(period_ms)
        _Appending.__init__(self, env, _AGE_LOW, _AGE_HIGH)

    def _age(self, info: dict[str, Any]) -> list[np.ndarray]:
        return [age_part(info.get("calf", {}).get("obs_age_ms", 0.0), self._period)]

    def _started(self, info: dict[str, Any]) -> list[np.ndarray]:
        return self._age(info)

    def _stepped(self, action: Any, info: dict[str, Any]) -> list[np.ndarray]:
        return self._age(info)
