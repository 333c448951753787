"""Device service: ``pinfactory device run``'s loop with a live ``device`` metrics record.

``params.config`` names a device.toml; without it the service writes one for server-only
frames of an emulated display to ``host:port``. Every 0.5 s it writes the record of
``device.metrics.LiveMetrics`` (the one ``pinfactory device run --metrics`` writes): the run's
counters, decisions per second and p50/p95 latency over the last window, whether the server is
connected, and the action sink's name and counters (HID/CAN sink state).
"""

from __future__ import annotations

import asyncio
import logging

from device.config import load_device_config
from device.metrics import LiveMetrics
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
    metrics = LiveMetrics(runtime, ctx.params["device_id"], ctx.metric, interval_s=0.5)
    try:
        while not ctx.stopping.is_set():
            await runtime.step()
            metrics.tick()
    finally:
        await runtime.close()
        metrics.close()
