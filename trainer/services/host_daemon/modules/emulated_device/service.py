"""Device service: ``pinfactory device run``'s loop with a live ``device`` metrics record.

The service writes its own ``WORK/device.toml`` (with the host's TOML writer, so no value can
add a table) for server-only frames of an emulated display to ``host:port``, from the
parameters its info.json declares; a deploy names no config file. Every 0.5 s it writes the
record of ``device.metrics.LiveMetrics`` (the one ``pinfactory device run --metrics``
writes): the run's counters, decisions per second and p50/p95 latency over the last window,
whether the server is connected, and the action sink's name and counters; every second the
frame it captured last (`device.metrics.Thumbnail`) for the console's view of the device.
"""

from __future__ import annotations

import asyncio
import logging

from device.config import load_device_config
from device.metrics import LiveMetrics, Thumbnail, thumbnail_path
from device.run_command import build_runtime
from trainer.services.host_daemon.service_context import ServiceContext
from trainer.services.host_daemon.toml_writer import dumps


def device_settings(p: dict) -> dict:
    """The device.toml tables for the declared parameters ``p``."""
    return {"server": {"host": p["host"], "port": p["port"], "device_id": p["device_id"]},
            "encoder": {"mode": "server-only"},
            "capture": {"type": "emulated", "mode": p["mode"]},
            "control": {"deadline_ms": p["deadline_ms"]},
            "actuator": {"type": p["actuator"]}}


def run(ctx: ServiceContext) -> int:
    """Run the device loop on the emulated display until the service is stopped."""
    p = ctx.params
    path = ctx.work_dir / "device.toml"
    path.write_text(dumps(device_settings(p)))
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
    metrics = LiveMetrics(runtime, ctx.params["device_id"], ctx.metric, interval_s=0.5,
                          thumbnail=Thumbnail(thumbnail_path(ctx.metrics_path), every_s=1.0))
    try:
        while not ctx.stopping.is_set():
            await runtime.step()
            metrics.tick()
    finally:
        await runtime.close()
        metrics.close()
