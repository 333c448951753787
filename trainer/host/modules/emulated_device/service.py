"""Device service: ``pinfactory device run``'s loop with a live ``device`` metrics record.

``params.config`` names a device.toml; without it the service writes one for server-only
frames of an emulated display to ``host:port``. Every 0.5 s it writes the run's counters
(``RunStats.summary``), decisions per second and p50/p95 latency over the last window, whether
the server is connected, and the action sink's name and counters (HID/CAN sink state).
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from device.config import load_device_config
from device.run_command import build_runtime

TOML = """[server]
host = "{host}"
port = {port}
device_id = "{device_id}"
[encoder]
mode = "server-only"
[capture]
type = "emulated"
mode = "{mode}"
[control]
deadline_ms = {deadline_ms}
[actuator]
type = "{actuator}"
"""


def run(ctx) -> int:
    p = ctx.params
    path = p["config"]
    if not path:
        path = ctx.work_dir / "device.toml"
        path.write_text(TOML.format(**p))
    logging.getLogger("device.actuate").setLevel(logging.WARNING)
    runtime = build_runtime(load_device_config(path))
    try:
        asyncio.run(_loop(ctx, runtime))
    finally:
        runtime.sink.release_all()
        runtime.sink.close()
        runtime.source.close()
    return 0


async def _loop(ctx, runtime) -> None:
    try:
        await runtime.connect_first(timeout=5.0)
    except asyncio.TimeoutError:
        ctx.log.warning("policy server not reachable yet; starting on the fallback")
    window_t, window_n = time.monotonic(), 0
    try:
        while not ctx.stopping.is_set():
            await runtime.step()
            if time.monotonic() - window_t >= 0.5:
                ctx.metric(_record(ctx, runtime, window_n, time.monotonic() - window_t))
                window_t, window_n = time.monotonic(), runtime.stats.decisions
    finally:
        await runtime.close()
        ctx.metric(_record(ctx, runtime, window_n, max(time.monotonic() - window_t, 1e-3)))


def _record(ctx, runtime, since: int, seconds: float) -> dict:
    stats = runtime.stats
    recent = stats.latency_ms[since:] or stats.latency_ms[-1:]
    s = stats.summary()
    return {"type": "device", "device_id": ctx.params["device_id"],
            "connected": runtime.connected,
            "decisions_per_s": round((stats.decisions - since) / seconds, 2),
            "latency_ms_p50": float(np.percentile(recent, 50)) if recent else None,
            "latency_ms_p95": float(np.percentile(recent, 95)) if recent else None,
            "fallbacks": stats.timeouts + stats.disconnected,
            **{k: s[k] for k in ("decisions", "actions", "timeouts", "disconnected",
                                 "reconnects", "bytes_per_decision")},
            "sink": {"name": getattr(runtime.sink, "name", type(runtime.sink).__name__),
                     **runtime.sink.counters()}}
