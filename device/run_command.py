"""`pinfactory device run --config device.toml`: build the runtime from the config and run it."""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import ssl

from bridge import connect_tcp
from device.actuate import HidActionSink, make_mapping
from device.capture.source import FrameSource, parse_mode
from device.config import DeviceConfig, load_device_config
from device.runtime import DeviceRuntime, Fallback
from device.systemd import notify
from shaders.preprocess import CropWindow

log = logging.getLogger(__name__)


def open_source(cfg: DeviceConfig) -> FrameSource:
    c = cfg.capture
    if c.source == "images":
        from device.capture.files import ImageFileSource

        return ImageFileSource(c.paths, fps=c.fps)
    if c.source == "x11":
        from device.capture.xdisplay import XDisplaySource

        return XDisplaySource(c.display, fps=c.fps)
    from device.capture.v4l2 import V4L2Source

    return V4L2Source(c.device, parse_mode(c.mode, "RGB8") if c.mode else None)


def open_sink(cfg: DeviceConfig):
    a = cfg.actuator
    if a.kind == "log":
        return lambda action: log.info("action %s", action)
    from device.hid.gadget import HidGadgetWriter, open_node

    mapping = make_mapping(a.mapping)
    return HidActionSink(mapping, HidGadgetWriter(mapping.function, open_node(a.node)))


def build_runtime(cfg: DeviceConfig) -> DeviceRuntime:
    from device.executors import open_bundle_executor

    encoder = (open_bundle_executor(cfg.encoder.bundle, cfg.encoder.executor)
               if cfg.encoder.mode == "split" else None)
    s = cfg.server
    context = ssl.create_default_context() if s.tls else None
    connect = functools.partial(connect_tcp, s.host, s.port, device_id=s.device_id,
                                key=cfg.key(), ssl_context=context,
                                server_hostname=s.server_hostname)
    fallback = Fallback(cfg.control.fallback, noop_action=cfg.control.noop_action)
    crop = CropWindow(*cfg.capture.crop) if cfg.capture.crop else None
    return DeviceRuntime(open_source(cfg), encoder, open_sink(cfg), connect,
                         deadline_s=cfg.control.deadline_ms / 1e3, fallback=fallback, crop=crop)


def run_device(config_path: str, decisions: int | None = None) -> int:
    cfg = load_device_config(config_path)
    runtime = build_runtime(cfg)
    limit = decisions if decisions is not None else (cfg.control.decisions or None)

    async def main() -> None:
        try:
            await runtime.connect_first(timeout=5.0)
        except asyncio.TimeoutError:
            log.warning("policy server not reachable yet; starting on the fallback")
        notify("READY=1")
        try:
            while limit is None or runtime.stats.decisions < limit:
                await runtime.step()
                notify("WATCHDOG=1")
        finally:
            await runtime.close()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    print(json.dumps(runtime.stats.summary()))
    return 0
