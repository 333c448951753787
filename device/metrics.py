"""Live metrics of the run loop: one JSON record per interval while it runs.

A record is ``{"type": "device", "device_id", "connected", "decisions_per_s",
"latency_ms_p50", "latency_ms_p95" (over the interval), "fallbacks" (timeouts + decisions made
while disconnected), the run's counters so far ("decisions", "actions", "timeouts",
"disconnected", "reconnects", "bytes_per_decision"), "sink": {"name", ...its counters}}``.
`pinfactory device run --metrics FILE` writes them as JSON lines, and the web console of
`pinfactory host` reads them (docs/host.md).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

COUNTERS = ("decisions", "actions", "timeouts", "disconnected", "reconnects",
            "bytes_per_decision")


class LiveMetrics:
    """Emits a record of `runtime` through `emit` whenever `interval_s` has gone by since the
    last (call `tick` after each decision, `close` once at the end for the last record)."""

    def __init__(self, runtime: Any, device_id: str, emit: Callable[[dict], None],
                 interval_s: float = 0.5) -> None:
        if not interval_s > 0:
            raise ValueError(f"metrics interval = {interval_s} s: must be > 0")
        self.runtime = runtime
        self.device_id = device_id
        self.emit = emit
        self.interval_s = interval_s
        self._window_t = time.monotonic()
        self._window_start = runtime.stats.decisions

    @classmethod
    def to_file(cls, runtime: Any, device_id: str, path: str | Path,
                interval_s: float = 0.5) -> LiveMetrics:
        """Records appended to `path` as JSON lines, each flushed when written."""
        handle: IO[str] = open(path, "a", encoding="utf-8")  # noqa: SIM115 (closed by close())

        def write(record: dict) -> None:
            handle.write(json.dumps(record) + "\n")
            handle.flush()

        metrics = cls(runtime, device_id, write, interval_s)
        metrics._handle = handle
        return metrics

    def tick(self) -> None:
        """Emit a record if the interval is over."""
        if time.monotonic() - self._window_t >= self.interval_s:
            self._emit_window()

    def close(self) -> None:
        """Emit the last (partial) interval's record and close the file, if any."""
        self._emit_window()
        handle = getattr(self, "_handle", None)
        if handle is not None:
            handle.close()

    def record(self, seconds: float) -> dict:
        """The record of the interval that began `seconds` ago."""
        rt = self.runtime
        stats = rt.stats
        since = self._window_start
        recent = stats.latency_ms[since:] or stats.latency_ms[-1:]
        summary = stats.summary()
        return {"type": "device", "device_id": self.device_id, "connected": rt.connected,
                "decisions_per_s": round((stats.decisions - since) / max(seconds, 1e-3), 2),
                "latency_ms_p50": float(np.percentile(recent, 50)) if recent else None,
                "latency_ms_p95": float(np.percentile(recent, 95)) if recent else None,
                "fallbacks": stats.timeouts + stats.disconnected,
                **{k: summary[k] for k in COUNTERS},
                "sink": {"name": getattr(rt.sink, "name", type(rt.sink).__name__),
                         **rt.sink.counters()}}

    def _emit_window(self) -> None:
        now = time.monotonic()
        self.emit(self.record(now - self._window_t))
        self._window_t, self._window_start = now, self.runtime.stats.decisions
