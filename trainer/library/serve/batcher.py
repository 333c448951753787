"""Dynamic batching across devices that waits only for requests it knows are coming.

Each request carries a key (its session). A check runs on the event loop's next iteration
after a request arrives, so every request read from the sockets in one iteration is in the
queue when it runs. It dispatches the queue (up to ``max_batch``) as soon as any of these
holds:

1. the queue holds ``max_batch`` requests;
2. no other request is expected: every session active in the last ``active_window_s``
   seconds already has a request in the queue (a device with one request in flight sends its
   next only once answered, so waiting for it would only add latency);
3. the oldest queued request has waited ``max_delay_s``.

A lone device is therefore answered at once, with batches of one and no queueing delay,
whatever ``max_delay_s`` is. Under load, arrivals accumulate while a batch computes (the
batch runs on the loop's thread, so they wait in the socket buffers) and the next check takes
them all; ``max_delay_s`` bounds how long a forming batch waits for the active sessions that
have not sent yet. ``max_delay_s = 0`` never waits (each check dispatches what has arrived);
``max_batch = 1`` turns batching off.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class BatchRecord:
    """One dispatched batch: its size, how long its oldest request waited, its compute time."""

    size: int
    queue_ms: float
    compute_ms: float


@dataclass
class _Request:
    item: Any
    key: Hashable
    future: asyncio.Future
    t_submit: float


class DynamicBatcher:
    """Groups requests into calls of ``run_batch(items) -> results`` (same length, same order).

    ``run_batch`` runs on the event loop's thread; an exception fails every request of its
    batch. ``on_batch`` receives a ``BatchRecord`` after each batch.
    """

    def __init__(self, run_batch: Callable[[list[Any]], list[Any]], max_batch: int = 64,
                 max_delay_s: float = 0.002,
                 on_batch: Callable[[BatchRecord], None] | None = None,
                 active_window_s: float = 1.0) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch = {max_batch}: must be >= 1")
        if max_delay_s < 0:
            raise ValueError(f"max_delay_s = {max_delay_s}: must be >= 0")
        if active_window_s <= 0:
            raise ValueError(f"active_window_s = {active_window_s}: must be > 0")
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.max_delay_s = max_delay_s
        self.on_batch = on_batch
        self.active_window_s = active_window_s
        self._queue: list[_Request] = []
        self._last_seen: dict[Hashable, float] = {}
        self._check_scheduled = False
        self._timer: asyncio.TimerHandle | None = None

    @property
    def queued(self) -> int:
        """Requests waiting for a batch."""
        return len(self._queue)

    def submit(self, item: Any, key: Hashable = None) -> asyncio.Future:
        """Queue one request from session ``key``; the future resolves to its result."""
        loop = asyncio.get_running_loop()
        now = time.perf_counter()
        future = loop.create_future()
        self._queue.append(_Request(item, key, future, now))
        self._last_seen[key] = now
        if not self._check_scheduled:
            self._check_scheduled = True
            loop.call_soon(self._check)
        return future

    def forget(self, key: Hashable) -> None:
        """Session ``key`` has ended: stop expecting requests from it."""
        self._last_seen.pop(key, None)

    def expected(self, now: float | None = None) -> int:
        """Sessions active within ``active_window_s`` that have no request queued."""
        now = time.perf_counter() if now is None else now
        horizon = now - self.active_window_s
        stale = [k for k, t in self._last_seen.items() if t < horizon]
        for key in stale:
            del self._last_seen[key]
        queued = {r.key for r in self._queue}
        return sum(1 for k in self._last_seen if k not in queued)

    def _check(self) -> None:
        self._check_scheduled = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        while self._queue:
            now = time.perf_counter()
            waited = now - self._queue[0].t_submit
            if (len(self._queue) < self.max_batch and waited < self.max_delay_s
                    and self.expected(now) > 0):
                remaining = self.max_delay_s - waited
                self._timer = asyncio.get_running_loop().call_later(remaining, self._check)
                return
            batch, self._queue = self._queue[:self.max_batch], self._queue[self.max_batch:]
            self._dispatch(batch, now)

    def _dispatch(self, batch: list[_Request], t0: float) -> None:
        try:
            results = self.run_batch([r.item for r in batch])
            if len(results) != len(batch):
                raise RuntimeError(f"run_batch returned {len(results)} results for "
                                   f"{len(batch)} requests")
            error = None
        except Exception as exc:  # one bad batch must not stop the server
            results, error = [None] * len(batch), exc
        t1 = time.perf_counter()
        for request, result in zip(batch, results, strict=True):
            if request.future.done():  # its session went away
                continue
            if error is not None:
                request.future.set_exception(error)
            else:
                request.future.set_result(result)
        if self.on_batch is not None:
            self.on_batch(BatchRecord(len(batch), (t0 - batch[0].t_submit) * 1e3,
                                      (t1 - t0) * 1e3))

    def close(self) -> None:
        """Cancel the pending timer and every queued request."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        for request in self._queue:
            request.future.cancel()
        self._queue.clear()
