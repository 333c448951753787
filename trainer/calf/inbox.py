"""The environment's side of real-time action delivery: which ACTION applies at each tick.

``ActionInbox`` takes every ACTION of the current episode stream off a bridge connection and
answers, per environment tick, what to apply: the newest action (the thesis's rule), or under
an action schedule the entry of the newest plan covering the tick, the starter opening the
episode (the real-time twin of ``trainer.calf.channel.PlanReceiver``; see
``trainer.calf.realtime``).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from bridge import Action, Connection
from trainer.calf.tracer import LatencyTracer


class ActionInbox:
    """The ACTIONs of the current episode stream, and what to apply at each tick.

    Without a schedule: the newest by (echoed seq, reply time). With a schedule of ``L``
    ticks and plans of ``H``: the entry for the tick of the newest plan that covers it, a plan
    decided on the observation of tick ``s`` covering ticks ``s + L .. s + L + H - 1``, and
    the starter (the one decision on the reset observation, seq 0) ticks ``0 .. H - 1``.
    """

    def __init__(self, tracer: LatencyTracer | None, schedule: int = 0, plan: int = 1) -> None:
        self.stream = -1
        self.newest: Action | None = None
        self.starter: Action | None = None
        self.arrived = asyncio.Event()
        self.late = 0
        self._schedule = schedule
        self._plan = plan
        self._pending: dict[int, Action] = {}
        self._tick = -1
        self._tracer = tracer

    @property
    def scheduled(self) -> bool:
        return self._schedule > 0

    def start(self, stream: int) -> None:
        self.stream, self.newest, self.starter = stream, None, None
        self._pending.clear()
        self._tick = -1
        self.arrived.clear()

    def _entry(self, packet: Action, index: int) -> Any:
        return packet.value if self._plan == 1 else packet.value[index]

    def due(self, tick: int) -> tuple[Action, Any] | None:
        """The ACTION in force at ``tick`` and its value then (None: hold the last one)."""
        self._tick = tick
        if not self._schedule:
            newest = self.newest
            return None if newest is None else (newest, newest.value)
        first_due = tick - self._schedule
        best = None
        for seq in list(self._pending):
            if seq + self._plan <= first_due:
                del self._pending[seq]
            elif seq <= first_due and (best is None or seq > best):
                best = seq
        if best is not None:
            packet = self._pending[best]
            return packet, self._entry(packet, first_due - best)
        if self.starter is not None and tick < self._plan:
            return self.starter, self._entry(self.starter, tick)
        return None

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
                if packet.seq == 0:
                    if self.starter is None:
                        self.starter = packet
                        self.arrived.set()
                    continue
                if packet.seq + self._schedule <= self._tick:
                    self.late += 1  # its first tick has passed
                held = self._pending.get(packet.seq)
                if held is None or packet.t_reply_ns > held.t_reply_ns:
                    self._pending[packet.seq] = packet
                continue
            best = self.newest
            if best is None or (packet.seq, packet.t_reply_ns) > (best.seq, best.t_reply_ns):
                self.newest = packet
                self.arrived.set()
