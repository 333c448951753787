"""Runtime state of one link direction: packet fate on send, newest-wins delivery on receive.

``Transmitter`` runs a link's toxics (``trainer.library.net.models``) and decides, per packet, when
it arrives (or that it never does). ``NewestReceiver`` holds packets in flight in a heap ordered
by arrival time and applies the reordering rule of ``trainer.library.net.models``: the receiver uses
the newest item (highest sequence number) that has arrived; an arrival older than the newest
already delivered is stale, dropped and counted. Ties in arrival time are broken by sequence
number, so delivery is fully deterministic. ``PlanReceiver`` is the receiving end of an
action schedule (``trainer.lab.calf.virtual_clock``).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Any

import numpy as np

from trainer.library.net.models import LinkModel, TransmitQueue


class Transmitter:
    """Per-packet fate on one link: its toxics' stages in order (queue, loss, delay, extras).

    ``sent`` counts packets offered; ``queue_drops`` those a full transmit queue dropped and
    ``lost`` those any other stage dropped.
    """

    __slots__ = ("_stages", "_is_queue", "sent", "lost", "queue_drops")

    def __init__(self, link: LinkModel, seed: np.random.SeedSequence) -> None:
        self._stages = link.start(seed)
        self._is_queue = [isinstance(s, TransmitQueue) for s in self._stages]
        self.sent = 0
        self.lost = 0
        self.queue_drops = 0

    def send(self, t_ms: float, bits: float = 0.0) -> float | None:
        """Offer a packet at ``t_ms``; its arrival time in ms, or None if dropped or lost."""
        self.sent += 1
        t: float | None = t_ms
        for i, stage in enumerate(self._stages):
            t = stage(t, bits)
            if t is None:
                if self._is_queue[i]:
                    self.queue_drops += 1
                else:
                    self.lost += 1
                return None
        return t

    def clear(self) -> None:
        """Forget any queue backlog (the clock restarts); random streams and counts continue."""
        for stage in self._stages:
            stage.clear()


class NewestReceiver:
    """Packets in flight, delivered newest-wins when their arrival time has come."""

    __slots__ = ("_heap", "latest", "latest_seq", "latest_sent_ms", "stale", "delivered",
                 "on_deliver")

    def __init__(self, on_deliver: Callable[[Any], None] | None = None) -> None:
        self._heap: list[tuple[float, int, float, Any]] = []
        self.on_deliver = on_deliver
        self.latest: Any = None
        self.latest_seq = -1
        self.latest_sent_ms = 0.0
        self.stale = 0
        self.delivered = 0

    def reset(self, item: Any = None, seq: int = -1, sent_ms: float = 0.0) -> None:
        """Empty the heap and start from ``item`` as the newest delivered (if given)."""
        self._heap.clear()
        self.latest, self.latest_seq, self.latest_sent_ms = item, seq, sent_ms

    def push(self, arrival_ms: float, seq: int, sent_ms: float, item: Any) -> None:
        """Put an item in flight; ``seq`` must increase with send order."""
        heapq.heappush(self._heap, (arrival_ms, seq, sent_ms, item))

    def poll(self, now_ms: float) -> bool:
        """Deliver everything that has arrived by ``now_ms``; True if ``latest`` changed."""
        heap = self._heap
        changed = False
        while heap and heap[0][0] <= now_ms:
            _, seq, sent_ms, item = heapq.heappop(heap)
            if seq <= self.latest_seq:
                self.stale += 1
                continue
            self.latest, self.latest_seq, self.latest_sent_ms = item, seq, sent_ms
            self.delivered += 1
            changed = True
            if self.on_deliver is not None:
                self.on_deliver(item)
        return changed

    @property
    def in_flight(self) -> int:
        return len(self._heap)


class PlanReceiver:
    """Scheduled action plans in flight, and the entry that applies at each tick.

    A plan decided on the observation of tick ``s`` covers ticks ``s + L .. s + L + H - 1``
    (``L``: the schedule, ``H``: the plan's length). At tick ``k`` the receiver uses, among
    the plans that have arrived by then and cover ``k``, the newest (highest key: observation
    tick first, then decision), and applies its entry for ``k``. A plan that arrives after its
    first tick has passed is counted ``late`` (its later entries still count). Keys are any
    mutually comparable values; ``tag`` rides along with a plan and is returned with its
    entries. Used by the virtual clock (times in ms) and by the real-time inbox (times in
    ticks, ``period_ms`` 1).
    """

    __slots__ = ("_period", "_heap", "_arrived", "late")

    def __init__(self, period_ms: float) -> None:
        self._period = period_ms
        self._heap: list[tuple[float, Any, int, tuple[Any, ...], Any]] = []
        self._arrived: dict[Any, tuple[int, tuple[Any, ...], Any]] = {}
        self.late = 0

    def reset(self) -> None:
        """Forget every plan (a new episode); the late count continues."""
        self._heap.clear()
        self._arrived.clear()

    def push(self, arrival_ms: float, key: Any, first_tick: int, entries: tuple[Any, ...],
             tag: Any = None) -> None:
        """Put a plan in flight: ``entries[i]`` is for tick ``first_tick + i``."""
        heapq.heappush(self._heap, (arrival_ms, key, first_tick, entries, tag))

    def poll(self, tick: int, now_ms: float) -> tuple[Any, Any] | None:
        """The entry for ``tick`` and its plan's tag, or None (hold the last one)."""
        heap, arrived = self._heap, self._arrived
        while heap and heap[0][0] <= now_ms:
            arrival, key, first, entries, tag = heapq.heappop(heap)
            if arrival > first * self._period:
                self.late += 1
            arrived[key] = (first, entries, tag)
        best = None
        for key in list(arrived):
            first, entries, _ = arrived[key]
            if first + len(entries) <= tick:
                del arrived[key]
            elif first <= tick and (best is None or key > best):
                best = key
        if best is None:
            return None
        first, entries, tag = arrived[best]
        return entries[tick - first], tag
