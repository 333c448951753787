"""Dynamic batching across devices: gather requests up to `max_batch` or until the first one has
waited `max_delay_s`, run them together, answer each (as inference servers do)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class BatchRecord:
    size: int
    queue_ms: float  # how long the oldest request waited
    compute_ms: float


@dataclass
class DynamicBatcher:
    """`run_batch(items) -> results` (same length) is called on the event loop's thread."""

    run_batch: Callable[[list[Any]], list[Any]]
    max_batch: int = 64
    max_delay_s: float = 0.002
    on_batch: Callable[[BatchRecord], None] | None = None
    _queue: list[tuple[Any, asyncio.Future, float]] = field(default_factory=list)
    _wakeup: asyncio.Event | None = None
    _task: asyncio.Task | None = None

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch = {self.max_batch}: must be >= 1")
        if self.max_delay_s < 0:
            raise ValueError(f"max_delay_s = {self.max_delay_s}: must be >= 0")

    async def submit(self, item: Any) -> Any:
        """Queue one request and wait for its result."""
        if self._task is None:
            self._wakeup = asyncio.Event()
            self._task = asyncio.ensure_future(self._loop())
        future = asyncio.get_running_loop().create_future()
        self._queue.append((item, future, time.perf_counter()))
        self._wakeup.set()
        return await future

    async def _loop(self) -> None:
        while True:
            await self._wakeup.wait()
            self._wakeup.clear()
            while self._queue:
                first_t = self._queue[0][2]
                while len(self._queue) < self.max_batch:
                    remaining = self.max_delay_s - (time.perf_counter() - first_t)
                    if remaining <= 0:
                        break
                    try:
                        await asyncio.wait_for(self._wakeup.wait(), remaining)
                        self._wakeup.clear()
                    except asyncio.TimeoutError:
                        break
                batch, self._queue = self._queue[:self.max_batch], self._queue[self.max_batch:]
                t0 = time.perf_counter()
                try:
                    results = self.run_batch([item for item, _, _ in batch])
                    error = None
                except Exception as exc:  # one bad batch must not stop the server
                    results, error = [None] * len(batch), exc
                t1 = time.perf_counter()
                for (_, fut, _), res in zip(batch, results, strict=True):
                    if fut.done():
                        continue
                    if error is not None:
                        fut.set_exception(error)
                    else:
                        fut.set_result(res)
                if self.on_batch:
                    self.on_batch(BatchRecord(len(batch), (t0 - first_t) * 1e3, (t1 - t0) * 1e3))

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
