"""What the console shows, read from the JSON lines the parts already write.

``MetricsReader`` follows every ``*.jsonl`` file in the host's metrics directory and the
watched paths (new lines only, from where it left off) and files each record by its shape:

- ``{"type": "device", ...}`` (the emulated-device service) and the summary line
  ``pinfactory device run`` prints at its end (``decisions``, ``latency_ms_p50``, ``sink``):
  a device; its ``"thumbnail"`` names the PNG of its latest frame beside the file
  (`device.metrics.Thumbnail`), served by the console at ``/api/thumbnail/DEVICE``;
- ``{"type": "summary", "handler": ...}`` and ``{"type": "batch", ...}`` of
  ``pinfactory serve --metrics`` (trainer.library.serve.policy_server): a policy server,
  named by its summaries' ``"server"`` (`pinfactory serve --name`, by default the served run's
  directory name), else by its metrics file;
- ``{"type": "link", ...}``: a CALF link measured by the LatencyTracer;
- ``{"event": "act" | "call" | ...}`` in ``*.trace.jsonl``: a graph's call trace;
- ``{"type": "episode", ...}``: an environment's episode returns;
- TensorBoard event files under watched directories: training curves (scalars).
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path
from typing import Any

from trainer.library.graph.call_trace import EVENTS

HISTORY = 120
"""Points kept per series."""
TRACE_EVENTS = 400
TAIL_BYTES = 1 << 20
"""A file first seen longer than this is read from its last TAIL_BYTES only."""


class MetricsReader:
    """Tails metrics files and keeps the latest state and short histories for the console."""

    def __init__(self, metrics_dir: Path, watch: list[str] | None = None) -> None:
        self.metrics_dir = metrics_dir
        self.watch = [Path(w) for w in watch or []]
        self._offsets: dict[Path, int] = {}
        self._partial: dict[Path, bytes] = {}
        self._skip_line: set[Path] = set()
        self.devices: dict[str, dict[str, Any]] = {}
        self.servers: dict[str, dict[str, Any]] = {}
        self.links: dict[str, dict[str, Any]] = {}
        self.episodes: dict[str, deque] = {}
        self.traces: dict[str, deque] = {}
        self.history: dict[str, deque] = {}
        self.thumbnails: dict[str, Path] = {}  # device -> its latest frame (device.metrics)
        self._training: dict[str, Any] = {}
        self._training_read = 0.0

    def files(self) -> list[Path]:
        """The JSON-lines files followed now."""
        found = sorted(self.metrics_dir.glob("*.jsonl")) if self.metrics_dir.is_dir() else []
        for w in self.watch:
            found += sorted(w.rglob("*.jsonl")) if w.is_dir() else [w] if w.exists() else []
        return found

    def poll(self) -> None:
        """Read whatever was appended since the last poll."""
        for path in self.files():
            for record in self._new_records(path):
                self._file(path, record)

    def _new_records(self, path: Path) -> list[dict[str, Any]]:
        try:
            size = path.stat().st_size
            if path not in self._offsets and size > TAIL_BYTES:
                # a long history: only its end, from the first whole line there
                self._offsets[path], self._partial[path] = size - TAIL_BYTES, b""
                self._skip_line.add(path)
            start = self._offsets.get(path, 0)
            if size < start:  # truncated: start over
                start, self._partial[path] = 0, b""
            with open(path, "rb") as f:
                f.seek(start)
                chunk = f.read(min(size - start, 4 << 20))
        except OSError:
            return []
        self._offsets[path] = start + len(chunk)
        data = self._partial.get(path, b"") + chunk
        lines = data.split(b"\n")
        self._partial[path] = lines.pop()
        if path in self._skip_line and lines:
            self._skip_line.discard(path)
            lines.pop(0)
        out = []
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                out.append(record)
        return out

    def _series(self, key: str, t: float, value: Any) -> None:
        if value is None:
            return
        self.history.setdefault(key, deque(maxlen=HISTORY)).append([round(t, 3), value])

    def _file(self, path: Path, rec: dict[str, Any]) -> None:
        source = path.name.removesuffix(".jsonl")
        kind = rec.get("type")
        t = float(rec.get("t", time.time()))
        if rec.get("event") in EVENTS:
            self.traces.setdefault(source.removesuffix(".trace"),
                                   deque(maxlen=TRACE_EVENTS)).append(rec)
        elif kind == "device" or (kind is None and "decisions" in rec
                                  and "latency_ms_p50" in rec and "sink" in rec):
            name = str(rec.get("device_id") or source)
            self.devices[name] = {**rec, "source": source, "seen": time.time()}
            shown = rec.get("thumbnail")
            # only a picture beside the record's own file: a record cannot point elsewhere
            if isinstance(shown, str) and shown == Path(shown).name and shown.endswith(".png"):
                self.thumbnails[name] = path.parent / shown
            self._series(f"device/{name}/decisions_per_s", t, rec.get("decisions_per_s"))
            self._series(f"device/{name}/latency_ms_p95", t, rec.get("latency_ms_p95"))
        elif kind == "summary" and "handler" in rec:
            self.servers[source] = {**self.servers.get(source, {}), **rec, "source": source,
                                    "name": str(rec.get("server") or source)}
            self._series(f"server/{source}/queue_ms_p95", t, rec.get("queue_ms_p95"))
        elif kind == "batch":
            srv = self.servers.setdefault(source, {"source": source})
            srv["last_batch"] = rec
            self._series(f"server/{source}/batch_size", t, rec.get("size"))
            self._series(f"server/{source}/queue_ms", t, rec.get("queue_ms"))
        elif kind == "link":
            name = str(rec.get("link") or source)
            self.links[name] = {**rec, "source": source}
            self._series(f"link/{name}/uplink_ms_p50", t, rec.get("uplink_ms_p50"))
            self._series(f"link/{name}/loss", t, rec.get("loss"))
        elif kind == "episode":
            self.episodes.setdefault(source, deque(maxlen=HISTORY)).append(
                [rec.get("episode"), rec.get("return")])

    def training(self) -> dict[str, Any]:
        """Scalar curves of TensorBoard runs under the watched directories (at most every
        5 s re-read): ``{run: {tag: [[step, value], ...]}}``."""
        if time.monotonic() - self._training_read < 5.0:
            return self._training
        self._training_read = time.monotonic()
        runs = {p.parent for w in self.watch if w.is_dir() for p in w.rglob("events.out.*")}
        if not runs:
            return self._training
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        out: dict[str, Any] = {}
        for run in sorted(runs):
            acc = EventAccumulator(str(run), size_guidance={"scalars": 500})
            acc.Reload()
            out[str(run)] = {tag: [[e.step, round(e.value, 4)] for e in acc.Scalars(tag)]
                             for tag in acc.Tags().get("scalars", [])}
        self._training = out
        return out

    def snapshot(self) -> dict[str, Any]:
        """Everything the console's live pages draw, JSON-ready."""
        now = time.time()
        return {"t": now,
                "devices": [{**d, "stale_s": round(now - d["seen"], 1)}
                            for d in self.devices.values()],
                "servers": list(self.servers.values()), "links": list(self.links.values()),
                "episodes": {k: list(v) for k, v in self.episodes.items()},
                "traces": {k: list(v)[-200:] for k, v in self.traces.items()},
                "history": {k: list(v) for k, v in self.history.items()}}
