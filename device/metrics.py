"""Live metrics of the run loop: one JSON record per interval while it runs.

A record is ``{"type": "device", "device_id", "connected", "decisions_per_s",
"latency_ms_p50", "latency_ms_p95" (over the interval's decisions, its last 4096 at most: the
run's ring buffer, `device.bounded`), "fallbacks" (timeouts + decisions made
while disconnected), the run's counters so far ("decisions", "actions", "timeouts",
"disconnected", "reconnects", "bytes_per_decision"), "sink": {"name", ...its counters}}``.
`pinfactory device run --metrics FILE` writes them as JSON lines, and the web console of
`pinfactory host` reads them (docs/host.md). The file rotates by size (`RotatingWriter`:
FILE, FILE.1 ... FILE.3 of 10 MiB each by default), so a run of months stays within 40 MiB.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from device.bounded import DEFAULT_BACKUPS, DEFAULT_MAX_BYTES, RotatingWriter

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
        self._window_samples = runtime.stats.latency_ms.count

    @classmethod
    def to_file(cls, runtime: Any, device_id: str, path: str | Path,
                interval_s: float = 0.5, *, max_bytes: int = DEFAULT_MAX_BYTES,
                backups: int = DEFAULT_BACKUPS) -> LiveMetrics:
        """Records appended to `path` as JSON lines, each flushed when written; the file
        rotates at `max_bytes` keeping `backups` older ones (`device.bounded.RotatingWriter`)."""
        handle = RotatingWriter(path, max_bytes, backups)

        def write(record: dict) -> None:
            handle.write(json.dumps(record) + "\n")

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
        lat = stats.latency_ms
        recent = lat.last(lat.count - self._window_samples) if lat.count > self._window_samples \
            else lat.last(1)
        summary = stats.summary()
        return {"type": "device", "device_id": self.device_id, "connected": rt.connected,
                "decisions_per_s": round((stats.decisions - since) / max(seconds, 1e-3), 2),
                "latency_ms_p50": float(np.percentile(recent, 50)) if recent.size else None,
                "latency_ms_p95": float(np.percentile(recent, 95)) if recent.size else None,
                "fallbacks": stats.timeouts + stats.disconnected,
                **{k: summary[k] for k in COUNTERS},
                "sink": {"name": getattr(rt.sink, "name", type(rt.sink).__name__),
                         **rt.sink.counters()}}

    def _emit_window(self) -> None:
        now = time.monotonic()
        self.emit(self.record(now - self._window_t))
        self._window_t, self._window_start = now, self.runtime.stats.decisions
        self._window_samples = self.runtime.stats.latency_ms.count
