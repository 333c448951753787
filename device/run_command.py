"""`pinfactory device run --config device.toml`: build the runtime from the config and run it.

Also the starter pieces of the device commands: a commented ``device.toml`` (``device_toml``)
and one frame from any capture source (``open_capture``, ``capture_screenshot``).
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import ssl
from collections.abc import Mapping
from pathlib import Path

from bridge import connect_tcp
from device.actuate import HidActionSink, make_mapping
from device.capture.source import FrameSource, NoSignal, parse_mode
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


DEVICE_TOML = """\
# device.toml: the edge runtime's config, read by `pinfactory device run --config FILE`.
# A commented-out key shows its default, or an example where it has none; docs/config.md
# lists every key.

# The policy server (`pinfactory serve`).
[server]
host = {server_host}
port = {server_port}
# This device's id; the server's key store (`pinfactory keys new`) must hold it.
device_id = {server_device_id}
# The device's key as bare hex; leave out for an open server.
{key_file_line}
# TLS to the server; server_hostname then names its certificate.
# tls = {server_tls}
# server_hostname = "policy.example"

# The encoder bundle `pinfactory export` wrote.
[encoder]
bundle = {encoder_bundle}
# "gl" (OpenGL ES shaders) or "numpy" (the CPU fallback).
executor = {encoder_executor}
# "split" sends feature maps; "server-only" sends raw frames (the baseline).
# mode = {encoder_mode}

# Where frames come from: "v4l2" (an HDMI/DP-to-CSI bridge or UVC dongle), "x11" or "images".
[capture]
source = {capture_source}
{capture_lines}
# fps = {capture_fps}
# The window to encode: x, y, width, height.
# crop = [0, 0, 640, 480]

# The decision loop: how long an answer may take before the fallback acts ("hold" repeats
# the last action, "noop" sends noop_action), and how many decisions to make (0: forever).
[control]
# deadline_ms = {control_deadline_ms}
# fallback = {control_fallback}
# noop_action = {control_noop_action}
decisions = {control_decisions}

# Where actions go: "hid" (the USB gadget's report node) or "log" (print them).
[actuator]
kind = {actuator_kind}
# "keys", "nudge", "absolute" or "chord".
# mapping = {actuator_mapping}
# node = {actuator_node}

# The USB gadget's [gadget] table, read by `pinfactory firmware setup`, may share this file;
# see firmware/device.example.toml.
"""


def _toml(value: object) -> str:
    # JSON booleans, numbers, strings and lists of strings are valid TOML values
    return json.dumps(value)


def device_toml(settings: Mapping[str, Mapping[str, object]] | None = None) -> str:
    """A commented run-loop ``device.toml``; ``load_device_config`` reads it as written.

    ``settings`` gives values by table and key (``{"server": {"port": 7700}}``); every other
    key shows the schema's default. ``[capture] paths`` makes the source ``"images"``.
    """
    defaults = DeviceConfig()
    tables = {name: dict(vars(getattr(defaults, name)))
              for name in ("server", "encoder", "capture", "control", "actuator")}
    for table, values in (settings or {}).items():
        unknown = sorted(set(values) - set(tables.get(table, {})))
        if table not in tables or unknown:
            raise ValueError(f"device_toml: [{table}] {unknown or ''} is not a run-loop setting")
        tables[table].update(values)
    capture = tables["capture"]
    if (settings or {}).get("capture", {}).get("paths"):
        capture["source"] = "images"
    if capture["source"] == "images" and not capture["paths"]:
        raise ValueError("[capture] source = 'images' needs at least one image path")
    lines = {"v4l2": f"device = {_toml(capture['device'])}\n"
                     "# The mode to ask the device for, WIDTHxHEIGHT@HZ.\n"
                     "# mode = \"1280x720@30\"",
             "x11": f"# The X display to grab.\ndisplay = {_toml(capture['display'])}",
             "images": f"# Image files, played in order, looping.\npaths = "
                       f"{_toml(capture['paths'])}"}
    if capture["source"] not in lines:
        raise ValueError(f"[capture] source = {capture['source']!r}: must be one of "
                         f"{', '.join(lines)}")
    shown = {f"{table}_{key}": _toml(value) for table, values in tables.items()
             for key, value in values.items()}
    key_file = tables["server"]["key_file"]
    key_file_line = (f"key_file = {_toml(key_file)}" if key_file is not None
                     else '# key_file = "/etc/pinfactory/device.key"')
    return DEVICE_TOML.format(capture_lines=lines[str(capture["source"])],
                              key_file_line=key_file_line, **shown)


class _TestPattern:
    """Colour bars over a grey ramp: what the emulated capture shows with no host attached."""

    BARS = ((192, 192, 192), (192, 192, 0), (0, 192, 192), (0, 192, 0), (192, 0, 192),
            (192, 0, 0), (0, 0, 192))

    def __init__(self, width: int, height: int) -> None:
        import numpy as np

        image = np.zeros((height, width, 3), np.uint8)
        split = height * 3 // 4
        columns = np.arange(width) * len(self.BARS) // width
        image[:split] = np.asarray(self.BARS, np.uint8)[columns][None]
        ramp = (np.arange(width) * 255 // max(width - 1, 1)).astype(np.uint8)
        image[split:] = ramp[None, :, None]
        self.image = image

    def __call__(self):
        return self.image


def open_capture(source: str, *, images: list[str] | None = None, display: str = ":0",
                 capture_device: str = "/dev/video0", mode: str | None = None) -> FrameSource:
    """A capture source by name: ``emulated`` (a test pattern), ``files``/``images``, ``x11``
    or ``v4l2``, as the run loop opens it."""
    if source == "emulated":
        from device.capture.source import EmulatedDisplayPort

        display_mode = parse_mode(mode or "640x480@60")
        return EmulatedDisplayPort(_TestPattern(display_mode.width, display_mode.height),
                                   display_mode, realtime=False)
    if source in ("files", "images") and not images:
        raise ValueError(f"--source {source} needs image files (--images PATH...)")
    cfg = DeviceConfig()
    cfg.capture.source = "images" if source == "files" else source
    cfg.capture.paths = list(images or [])
    cfg.capture.display = display
    cfg.capture.device = capture_device
    cfg.capture.mode = mode
    try:
        return open_source(cfg)
    except NoSignal as exc:
        raise RuntimeError(str(exc)) from None


def capture_screenshot(source: FrameSource, out: str | Path) -> tuple[int, int]:
    """Grab one frame from ``source`` and save it as an image (format from the suffix)."""
    from PIL import Image

    try:
        frame = asyncio.run(source.next_frame())
    except NoSignal as exc:
        raise RuntimeError(str(exc)) from None
    finally:
        source.close()
    pixels = frame.pixels
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels, "RGBA" if pixels.shape[2] == 4 else "RGB").save(out)
    return pixels.shape[1], pixels.shape[0]
