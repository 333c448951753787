"""Gymnasium wrappers that put an ``EdgeModel`` between environment and policy, in simulated time.

``NetworkDelay`` is the link: it delays, drops and reorders observations and actions; the
augmentations (``trainer.lab.calf.augment``: ``FrameStack``, ``ActionHistory``,
``ScheduledActions``, ``ObservationAge``) wrap it, one concern each. ``virtual_clock`` builds
the whole stack from one set of options.

Time model (no sleeping): step ``k`` happens at ``t_k = k * period_ms``.

1. The policy's action ``a_k`` (chosen from the newest observation that had arrived by
   ``t_k``) is sent on the **downlink** at ``t_k`` and arrives at ``t_k + delay`` or is lost.
2. The environment applies the newest action that has arrived by ``t_k``; if none has
   arrived since the last one it holds the last applied action; before any action has ever
   arrived in the episode it applies ``default_action`` (zeros / the space's first element
   unless configured).
3. The environment advances one period; the observation it emits describes ``t_{k+1}`` and
   is sent on the **uplink** at ``t_{k+1}``.
4. The observation returned is the newest (highest sequence) one that has arrived by
   ``t_{k+1}``; stale late arrivals are dropped and counted (see ``trainer.library.net.models``).

Action schedule (optional, ``action_schedule_ms`` = D > 0): instead of step 2's "newest
arrival", every action is applied exactly D after the observation it was decided on was sent
(its tick plus D / period ticks): an earlier arrival waits, a later one is counted late
(``act_late``) and missed its tick, and the environment holds the last applied action for a
tick whose action is missing. Episode start: the first action, decided on the reset
observation, is the *starter*: it applies from tick 0 (the device starts the episode when it
arrives, so like the reset observation it is subject to neither delay nor loss) and, being a
plan, covers the ticks before the first scheduled one when ``plan_length`` > D / period
(uncovered ticks hold its last entry); later decisions on the reset observation are not
sent, so a device knows any action for tick 0 as the starter. This turns the downlink's
jitter into a fixed, known delay (plus loss) that a policy can predict through; actions are
tagged with their observation's tick, so on real hardware the device needs no clock shared
with the policy. Among several actions decided on the same observation the one sent last
wins. Zero (the default) is the rule above.

Action plans (``plan_length`` = H > 1, with a schedule): the policy's action is a plan of H
actions for the H ticks from its scheduled tick on (a ``MultiDiscrete`` / stacked ``Box``
space); each tick applies the entry of the newest plan that has arrived and covers it, so a
lost or late plan is covered by the one before it.

The schedule and plans are part of ``NetworkDelay``, not wrappers of their own: they are the
downlink's receiving rule, and which action applies at a tick depends on when each packet
arrives in the link's simulated time, which only the link knows.

Initial observation rule: the observation from ``reset`` is available to the policy
immediately (age 0) and is not subject to loss, so the policy always has something to act on.

Zero delay and no loss (the ``baseline`` regime) make the wrapper transparent: the applied
action is the one just chosen and the observation is the one just emitted.

Rewards, ``terminated`` and ``truncated`` pass through undelayed: they are training signals,
not part of the control loop.

Seeding: the link's random streams are derived from ``reset(seed=...)`` (or the
constructor's ``seed``); a reset without a seed continues the streams, so a seeded run is
reproducible episode after episode, as under SB3's vectorised auto-reset.

``info["calf"]`` holds, per step: ``obs_tick`` (the tick the returned observation describes,
0 for the reset observation), ``obs_age_ms`` (now minus the send time of the observation
returned), ``act_age_ms`` (age of the applied action when it was applied; None for the
default), ``act_entry`` (under a schedule: which entry of its plan the applied action is; None
when the last action is held or before any), and per-episode counts ``obs_lost``,
``obs_dropped`` (full queue), ``obs_stale``, ``act_lost``, ``act_dropped``, ``act_stale``,
``act_late`` (action schedule only). ``info["net"]`` tells the augmentations what crossed the
link this step: ``arrived`` (the observations delivered, in delivery order) and ``sent``
(``(first_tick, entries)`` of the action sent, or None when none was).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from trainer.lab.calf.augment import ActionHistory, FrameStack, ObservationAge, ScheduledActions
from trainer.library.net.channel import NewestReceiver, PlanReceiver, Transmitter
from trainer.library.net.models import EdgeModel

# Mixed into the seed so the shim's streams differ from the environment's own for one seed.
_SEED_SALT = 0xCA1F
_HEADER_BITS = 5 * 8  # the wire protocol's frame header
# Scheduled actions are ordered by (observation tick, decision): one key, observation major.
_DECISION_SPAN = 1 << 32


def _body_bits(space: spaces.Space) -> int:
    if isinstance(space, spaces.Discrete):
        return 32
    if isinstance(space, spaces.Dict):
        return sum(_body_bits(s) for s in space.spaces.values())
    if isinstance(space, spaces.Tuple):
        return sum(_body_bits(s) for s in space.spaces)
    itemsize = np.dtype(space.dtype).itemsize if space.dtype is not None else 4
    return 8 * itemsize * int(np.prod(space.shape or (1,)))


def payload_bits(space: spaces.Space) -> int:
    """Bits on the wire for one item of ``space``: its flat numeric payload plus a header."""
    return _HEADER_BITS + _body_bits(space)


def default_action_for(space: spaces.Space) -> Any:
    """The action applied before any arrives: the Discrete start, else zeros of the space."""
    if isinstance(space, spaces.Discrete):
        return np.int64(space.start)
    if isinstance(space, spaces.Box | spaces.MultiBinary | spaces.MultiDiscrete):
        return np.zeros(space.shape, dtype=space.dtype)
    raise ValueError(f"no default action for {space}; pass default_action=")


def schedule_ticks(action_schedule_ms: float, period_ms: float) -> int:
    """``action_schedule_ms`` in control periods; ValueError unless a whole number >= 0."""
    ticks = round(action_schedule_ms / period_ms) if action_schedule_ms >= 0 else -1
    if ticks < 0 or abs(ticks * period_ms - action_schedule_ms) > 1e-6 * period_ms:
        raise ValueError(f"action_schedule_ms={action_schedule_ms!r} is not a whole number "
                         f"(>= 0) of control periods of {period_ms} ms")
    return ticks


def plan_space(space: spaces.Space, length: int) -> spaces.Space:
    """The policy's action space for plans of ``length`` actions of ``space``."""
    if isinstance(space, spaces.Discrete):
        return spaces.MultiDiscrete([int(space.n)] * length, start=[int(space.start)] * length)
    if isinstance(space, spaces.Box):
        return spaces.Box(np.stack([space.low] * length), np.stack([space.high] * length),
                          dtype=space.dtype)
    raise ValueError(f"action plans support Discrete and Box action spaces, got {space}")


def plan_entries(action: Any, length: int, space: spaces.Space) -> tuple[Any, ...]:
    """A plan (or, for ``length`` 1, one action) as its per-tick actions of ``space``."""
    if length == 1:
        return (action,)
    flat = np.asarray(action)
    per_action = int(np.prod(space.shape or ()))
    if flat.size != length * per_action:
        raise ValueError(f"action of shape {flat.shape} is not a plan of {length} actions of "
                         f"{space}")
    if isinstance(space, spaces.Discrete):
        return tuple(np.int64(a) for a in flat.astype(np.int64).reshape(length))
    return tuple(flat.astype(space.dtype).reshape((length, *space.shape)))


def _snapshot(x: Any) -> Any:
    """Copy arrays that might be reused in place by whoever produced them."""
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, dict):
        return {k: _snapshot(v) for k, v in x.items()}
    return x


class NetworkDelay(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Delay, drop and reorder observations and actions with an ``EdgeModel`` in virtual time.

    Args:
        env: the environment (the edge device side).
        edge: the network model; uplink carries observations, downlink actions.
        period_ms: control period, the virtual time one ``step`` takes (CartPole: 20 ms).
        default_action: applied until the first action arrives in an episode.
        action_schedule_ms: if > 0, a whole number of periods: apply each action this long
            after its observation was sent (see the module docstring).
        plan_length: with a schedule, the number of consecutive ticks one action covers.
        obs_bits, action_bits: packet sizes for the bandwidth model (default from the spaces).
        seed: seeds the network streams until a ``reset(seed=...)`` reseeds them.

    ``entry_space`` is the environment's own action space (one plan entry); ``action_space``
    is the plan space when ``plan_length`` > 1.
    """

    def __init__(
        self,
        env: gym.Env,
        edge: EdgeModel,
        *,
        period_ms: float = 20.0,
        default_action: Any = None,
        action_schedule_ms: float = 0.0,
        plan_length: int = 1,
        obs_bits: int | None = None,
        action_bits: int | None = None,
        seed: int | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, edge=edge, period_ms=period_ms, default_action=default_action,
            action_schedule_ms=action_schedule_ms, plan_length=plan_length, obs_bits=obs_bits,
            action_bits=action_bits, seed=seed,
        )
        gym.Wrapper.__init__(self, env)
        if not isinstance(edge, EdgeModel):
            raise ValueError(f"edge={edge!r} is not an EdgeModel (see trainer.library.net.preset)")
        if not period_ms > 0:
            raise ValueError(f"period_ms={period_ms!r} is outside the allowed range (0, inf)")
        self.edge = edge
        self.period_ms = float(period_ms)
        self.schedule_ticks = schedule_ticks(action_schedule_ms, self.period_ms)
        self.action_schedule_ms = self.schedule_ticks * self.period_ms
        if plan_length < 1 or (plan_length > 1 and not self.schedule_ticks):
            raise ValueError(f"plan_length={plan_length!r} is outside the allowed range "
                             f"[1, {'inf' if self.schedule_ticks else 1}] (plans need a schedule)")
        self.plan_length = plan_length
        self.entry_space = env.action_space
        if plan_length > 1:
            self.action_space = plan_space(env.action_space, plan_length)
        if default_action is None:
            default_action = default_action_for(env.action_space)
        elif not env.action_space.contains(default_action):
            raise ValueError(f"default_action={default_action!r} is not in {env.action_space}")
        self.default_action = default_action
        self._obs_bits = payload_bits(env.observation_space) if obs_bits is None else obs_bits
        self._act_bits = payload_bits(env.action_space) if action_bits is None else action_bits

        self._arrived: list[Any] = []
        self._obs_rx = NewestReceiver(self._arrived.append)
        self._act_rx = NewestReceiver()
        self._plans = PlanReceiver(self.period_ms)
        self._seed(np.random.SeedSequence(seed) if seed is not None else np.random.SeedSequence())
        self._counts0 = (0, 0, 0, 0, 0, 0, 0)
        self._k = 0
        self._seq = 0
        self._applied: Any = default_action
        self._applied_sent_ms: float | None = None
        self._applied_entry: int | None = None

    def _seed(self, seq: np.random.SeedSequence) -> None:
        up, down = seq.spawn(2)
        self._up = Transmitter(self.edge.uplink, up)
        self._down = Transmitter(self.edge.downlink, down)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._seed(np.random.SeedSequence([seed, _SEED_SALT]))
        self._counts0 = (self._up.lost, self._up.queue_drops, self._down.lost,
                         self._down.queue_drops, self._obs_rx.stale, self._act_rx.stale,
                         self._plans.late)
        self._up.clear()
        self._down.clear()
        self._k = 0
        self._seq = 0
        self._applied = self.default_action
        self._applied_sent_ms = None
        self._applied_entry = None
        obs = _snapshot(obs)
        self._obs_rx.reset(obs, 0, 0.0)
        self._act_rx.reset()
        self._plans.reset()
        info = dict(info)
        info["calf"] = self._stats(0.0)
        info["net"] = {"arrived": (), "sent": None}
        return _snapshot(obs), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        period = self.period_ms
        now = self._k * period
        self._seq += 1
        seq = self._seq
        action = _snapshot(action)
        decided_on = self._obs_rx.latest_seq
        starter = self.schedule_ticks > 0 and self._k == 0
        # Under a schedule the reset observation gets one decision, the starter; later ones
        # on it are not sent (so on the wire every decision on tick 0 is the starter).
        silent = self.schedule_ticks > 0 and not starter and decided_on == 0
        first_tick = 0 if starter else decided_on + self.schedule_ticks
        entries = plan_entries(action, self.plan_length, self.env.action_space)
        if silent:
            arrival = None
        elif starter:
            arrival = now
        else:
            arrival = self._down.send(now, self._act_bits)
        if arrival is not None:
            if self.schedule_ticks:
                self._plans.push(arrival, decided_on * _DECISION_SPAN + seq, first_tick, entries,
                                 tag=(now, first_tick))
            else:
                self._act_rx.push(arrival, seq, now, action)
        if self.schedule_ticks:
            due = self._plans.poll(self._k, now)
            self._applied_entry = None
            if due is not None:
                self._applied, (self._applied_sent_ms, first) = due
                self._applied_entry = self._k - first
        elif self._act_rx.poll(now):
            self._applied = self._act_rx.latest
            self._applied_sent_ms = self._act_rx.latest_sent_ms

        obs, reward, terminated, truncated, info = self.env.step(self._applied)

        self._k += 1
        now = self._k * period
        arrival = self._up.send(now, self._obs_bits)
        if arrival is not None:
            self._obs_rx.push(arrival, seq, now, _snapshot(obs))
        obs_rx = self._obs_rx
        self._arrived.clear()
        obs_rx.poll(now)
        age = now - obs_rx.latest_sent_ms
        info["calf"] = self._stats(age)
        info["net"] = {"arrived": tuple(self._arrived),
                       "sent": None if silent else (first_tick, entries)}
        # A copy: the same observation may be returned again while nothing newer arrives.
        return _snapshot(obs_rx.latest), reward, terminated, truncated, info

    def _stats(self, age_ms: float) -> dict[str, Any]:
        c = self._counts0
        sent = self._applied_sent_ms
        applied_at = (self._k - 1) * self.period_ms
        return {
            "obs_tick": max(self._obs_rx.latest_seq, 0),
            "obs_age_ms": age_ms,
            "act_age_ms": None if sent is None else applied_at - sent,
            "act_entry": self._applied_entry,
            "obs_lost": self._up.lost - c[0],
            "obs_dropped": self._up.queue_drops - c[1],
            "obs_stale": self._obs_rx.stale - c[4],
            "act_lost": self._down.lost - c[2],
            "act_dropped": self._down.queue_drops - c[3],
            "act_stale": self._act_rx.stale - c[5],
            "act_late": self._plans.late - c[6],
        }

    @property
    def virtual_time_ms(self) -> float:
        """Virtual time since the last reset."""
        return self._k * self.period_ms


def virtual_clock(
    env: gym.Env,
    edge: EdgeModel,
    *,
    period_ms: float = 20.0,
    default_action: Any = None,
    frame_stack: int = 1,
    action_history: int = 0,
    age_feature: bool = False,
    action_schedule_ms: float = 0.0,
    plan_length: int = 1,
    obs_bits: int | None = None,
    action_bits: int | None = None,
    seed: int | None = None,
) -> gym.Env:
    """``env`` behind ``NetworkDelay`` with ``edge``, then the augmentations asked for.

    The stack, innermost first: ``NetworkDelay`` (period, default action, schedule, plans,
    packet sizes, seed), ``FrameStack`` (if ``frame_stack`` > 1), ``ActionHistory`` (if
    ``action_history`` > 0), ``ScheduledActions`` (under a schedule, when any augmentation is
    asked for), ``ObservationAge`` (if ``age_feature``). With any augmentation the
    observation is one flat float32 vector in that order (``trainer.lab.calf.augment``).
    """
    if frame_stack < 1:
        raise ValueError(f"frame_stack={frame_stack!r} is outside the allowed range [1, inf)")
    if action_history < 0:
        raise ValueError(
            f"action_history={action_history!r} is outside the allowed range [0, inf)")
    out: gym.Env = NetworkDelay(
        env, edge, period_ms=period_ms, default_action=default_action,
        action_schedule_ms=action_schedule_ms, plan_length=plan_length, obs_bits=obs_bits,
        action_bits=action_bits, seed=seed)
    if not (frame_stack > 1 or action_history > 0 or age_feature):
        return out
    entries = env.action_space
    if frame_stack > 1:
        out = FrameStack(out, frame_stack, flat=True)
    if action_history:
        out = ActionHistory(out, action_history, entries)
    ticks = schedule_ticks(action_schedule_ms, float(period_ms))
    if ticks:
        out = ScheduledActions(out, ticks, entries)
    if age_feature:
        out = ObservationAge(out, float(period_ms))
    return out
