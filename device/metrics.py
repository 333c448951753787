"""Live metrics of the run loop: one JSON record per interval while it runs.

A record is ``{"type": "device", "device_id", "connected", "decisions_per_s",
"latency_ms_p50", "latency_ms_p95" (over the interval's decisions, its last 4096 at most: the
run's ring buffer, `device.bounded`), "fallbacks" (timeouts + decisions made
while disconnected), the run's counters so far ("decisions", "actions", "timeouts",
"disconnected", "reconnects", "bytes_per_decision"), "sink": {"name", ...its counters}}``.
`pinfactory device run --metrics FILE` writes them as JSON lines, and the web console of
`pinfactory host` reads them (docs/host.md). The file rotates by size (`RotatingWriter`:
FILE, FILE.1 ... FILE.3 of 10 MiB each by default), so a run of months stays within 40 MiB.

With a `Thumbnail` (``device run --thumbnail-every S``), what the device sees is shown too: its
latest captured frame, 160 px wide with the crop it encodes outlined, replaces FILE's
``.frame.png`` every S seconds (one small file, replaced, never grown), and the records carry
``"thumbnail"`` (that file's name) and ``"last_action"`` (the action the sink last sent).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from device.bounded import DEFAULT_BACKUPS, DEFAULT_MAX_BYTES, RotatingWriter

COUNTERS = ("decisions", "actions", "timeouts", "disconnected", "reconnects",
            "bytes_per_decision")


THUMBNAIL_WIDTH = 160
CROP_OUTLINE = (255, 0, 0)


def thumbnail_path(metrics_path: str | Path) -> Path:
    """Where the thumbnail of the records in ``metrics_path`` goes: NAME.frame.png beside it."""
    path = Path(metrics_path)
    return path.with_name(path.name.removesuffix(".jsonl") + ".frame.png")


def small_rgb(frame: Any, width: int = THUMBNAIL_WIDTH) -> np.ndarray:
    """A frame's RGB picture subsampled to about ``width`` px (the same step down and across);
    a UYVY frame is subsampled before it is decoded, so a Pi never decodes the whole frame."""
    step = max(1, frame.shape[1] // width)
    uyvy = getattr(frame, "uyvy", None)
    if uyvy is None or step < 2:
        return np.ascontiguousarray(frame.pixels[::step, ::step, :3])
    from device.capture.colour import decode_uyvy

    every = step // 2  # a UYVY group holds two pixels: keep every `every`-th group ...
    groups = uyvy.reshape(uyvy.shape[0], -1, 4)[:: 2 * every, ::every]
    rgb = decode_uyvy(np.ascontiguousarray(groups).reshape(groups.shape[0], -1),
                      frame.encoding)
    return np.ascontiguousarray(rgb[:, ::2])  # ... and the first pixel of each


class Thumbnail:
    """The device's latest frame as a small PNG at ``path``, at most every ``every_s``
    seconds, with the crop it encodes outlined; written to a temporary file and renamed over
    the old one, so a reader never sees half a picture."""

    def __init__(self, path: str | Path, every_s: float = 2.0,
                 width: int = THUMBNAIL_WIDTH) -> None:
        if not every_s > 0:
            raise ValueError(f"thumbnail interval = {every_s} s: must be > 0")
        self.path = Path(path)
        self.every_s = every_s
        self.width = width
        self._next = 0.0
        self.written = 0

    def maybe_write(self, frame: Any, crop: Any = None) -> bool:
        """Write ``frame`` if the interval is over; True when it did."""
        now = time.monotonic()
        if frame is None or now < self._next:
            return False
        self._next = now + self.every_s
        from PIL import Image, ImageDraw

        rgb = small_rgb(frame, self.width)
        image = Image.fromarray(rgb)
        if crop is not None:
            sx = rgb.shape[1] / frame.shape[1]
            sy = rgb.shape[0] / frame.shape[0]
            box = (int(crop.x * sx), int(crop.y * sy),
                   max(int(crop.x * sx), int((crop.x + crop.width) * sx) - 1),
                   max(int(crop.y * sy), int((crop.y + crop.height) * sy) - 1))
            ImageDraw.Draw(image).rectangle(box, outline=CROP_OUTLINE)
        tmp = self.path.with_name(self.path.name + ".tmp")
        image.save(tmp, format="PNG")
        os.replace(tmp, self.path)
        self.written += 1
        return True


def json_action(action: Any) -> Any:
    """An action as JSON: a number, a list of numbers, or its text."""
    if action is None:
        return None
    value = np.asarray(action)
    if value.dtype.kind in "biuf":
        return value.tolist()
    return str(action)


def gl_objects(runtime: Any) -> dict[str, Any]:
    """``{"gl_objects": {kind: count}}`` of a runtime whose encoder runs on GL (asked of the
    driver, `device.gl.objects`), else nothing."""
    count = getattr(getattr(runtime, "encoder", None), "gl_objects", None)
    return {"gl_objects": count()} if callable(count) else {}


class LiveMetrics:
    """Emits a record of `runtime` through `emit` whenever `interval_s` has gone by since the
    last (call `tick` after each decision, `close` once at the end for the last record)."""

    def __init__(self, runtime: Any, device_id: str, emit: Callable[[dict], None],
                 interval_s: float = 0.5, thumbnail: Thumbnail | None = None) -> None:
        if not interval_s > 0:
            raise ValueError(f"metrics interval = {interval_s} s: must be > 0")
        self.runtime = runtime
        self.thumbnail = thumbnail
        self.device_id = device_id
        self.emit = emit
        self.interval_s = interval_s
        self._window_t = time.monotonic()
        self._window_start = runtime.stats.decisions
        self._window_samples = runtime.stats.latency_ms.count

    @classmethod
    def to_file(cls, runtime: Any, device_id: str, path: str | Path,
                interval_s: float = 0.5, *, max_bytes: int = DEFAULT_MAX_BYTES,
                backups: int = DEFAULT_BACKUPS,
                thumbnail_every_s: float = 0.0) -> LiveMetrics:
        """Records appended to `path` as JSON lines, each flushed when written; the file
        rotates at `max_bytes` keeping `backups` older ones (`device.bounded.RotatingWriter`).
        ``thumbnail_every_s`` > 0 also keeps a `Thumbnail` at `thumbnail_path` (path)."""
        handle = RotatingWriter(path, max_bytes, backups)

        def write(record: dict) -> None:
            handle.write(json.dumps(record) + "\n")

        thumbnail = (Thumbnail(thumbnail_path(path), thumbnail_every_s)
                     if thumbnail_every_s > 0 else None)
        metrics = cls(runtime, device_id, write, interval_s, thumbnail)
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
        shown = {}
        if self.thumbnail is not None:
            self.thumbnail.maybe_write(getattr(rt, "last_frame", None), getattr(rt, "crop", None))
            if self.thumbnail.written:
                shown = {"thumbnail": self.thumbnail.path.name,
                         "last_action": json_action(getattr(rt, "last_action", None))}
        return {"type": "device", "device_id": self.device_id, "connected": rt.connected,
                "decisions_per_s": round((stats.decisions - since) / max(seconds, 1e-3), 2),
                "latency_ms_p50": float(np.percentile(recent, 50)) if recent.size else None,
                "latency_ms_p95": float(np.percentile(recent, 95)) if recent.size else None,
                "fallbacks": stats.timeouts + stats.disconnected,
                **{k: summary[k] for k in COUNTERS},
                "sink": {"name": getattr(rt.sink, "name", type(rt.sink).__name__),
                         **rt.sink.counters()}, **shown, **gl_objects(rt)}

    def _emit_window(self) -> None:
        now = time.monotonic()
        self.emit(self.record(now - self._window_t))
        self._window_t, self._window_start = now, self.runtime.stats.decisions
        self._window_samples = self.runtime.stats.latency_ms.count
