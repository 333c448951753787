"""The environment's side of real-time action delivery: which ACTION applies at each tick.

``ActionInbox`` takes every ACTION of the current episode stream off a bridge connection and
answers, per environment tick, what to apply: the newest action (the thesis's rule), or under
an action schedule the entry of the newest plan covering the tick, the starter opening the
episode, chosen by the virtual clock's own ``trainer.library.net.channel.PlanReceiver`` (see
``trainer.lab.calf.realtime``).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from bridge import Action, Connection
from trainer.library.net.channel import PlanReceiver
from trainer.library.net.tracer import LatencyTracer


class ActionInbox:
    """The ACTIONs of the current episode stream, and what to apply at each tick.

    Without a schedule: the newest by (echoed seq, reply time). With a schedule of ``L``
    ticks and plans of ``H``: the entry for the tick of the newest plan that covers it, a plan
    decided on the observation of tick ``s`` covering ticks ``s + L .. s + L + H - 1``, and
    the starter (the one decision on the reset observation, seq 0) ticks ``0 .. H - 1``. The
    choice is the virtual clock's own ``PlanReceiver``, run in ticks: a plan that arrives
    while tick ``k`` is the last one applied counts as arriving at ``k + 1/2``.
    """

    def __init__(self, tracer: LatencyTracer | None, schedule: int = 0, plan: int = 1) -> None:
        self.stream = -1
        self.newest: Action | None = None
        self.starter: Action | None = None
        self.arrived = asyncio.Event()
        self._schedule = schedule
        self._plan = plan
        self._plans = PlanReceiver(period_ms=1.0)
        self._tick = -1
        self._tracer = tracer

    @property
    def scheduled(self) -> bool:
        return self._schedule > 0

    @property
    def late(self) -> int:
        """Plans seen so far that arrived after their first tick."""
        return self._plans.late

    def start(self, stream: int) -> None:
        self.stream, self.newest, self.starter = stream, None, None
        self._plans.reset()
        self._tick = -1
        self.arrived.clear()

    def due(self, tick: int) -> tuple[Action, Any] | None:
        """The ACTION in force at ``tick`` and its value then (None: hold the last one)."""
        self._tick = tick
        if not self._schedule:
            newest = self.newest
            return None if newest is None else (newest, newest.value)
        got = self._plans.poll(tick, tick)
        return None if got is None else (got[1], got[0])

    async def wait_starter(self, resend, period_s: float, timeout_s: float) -> None:
        """Wait for the starter, sending the reset observation again every period."""
        loop = asyncio.get_running_loop()
        give_up = loop.time() + timeout_s
        while self.starter is None:
            if loop.time() > give_up:
                raise TimeoutError(f"no starter ACTION for episode {self.stream} in "
                                   f"{timeout_s} s")
            try:
                await asyncio.wait_for(self.arrived.wait(), period_s)
            except TimeoutError:
                await resend()

    def _take_plan(self, packet: Action) -> None:
        entries = tuple(packet.value) if self._plan > 1 else (packet.value,)
        if packet.seq == 0:  # the starter; repeats of it are resent copies
            if self.starter is None:
                self.starter = packet
                self._plans.push(self._tick + 0.5, (0, -1), 0, entries, packet)
            return
        self._plans.push(self._tick + 0.5, (packet.seq, packet.t_reply_ns),
                         packet.seq + self._schedule, entries, packet)

    async def pump(self, conn: Connection) -> None:
        while True:
            packet = await conn.recv()
            if not isinstance(packet, Action):
                continue
            if self._tracer is not None:
                self._tracer.action_received(packet, time.monotonic_ns())
            if packet.stream_id != self.stream:
                continue
            if self._schedule:
                self._take_plan(packet)
            best = self.newest
            if best is None or (packet.seq, packet.t_reply_ns) > (best.seq, best.t_reply_ns):
                self.newest = packet
                self.arrived.set()
