"""`pinfactory device run --config device.toml`: build the runtime from the config and run it,
and release every key on the way out, whatever the way.

Exit status: 0 when the run ends as asked; 2 with one line on a mistake in the settings and on
a refusal that no retry mends (``device.runtime.ServerRefused``: a wrong key or device id, a
bundle the server does not serve, an NKey the hub refuses), without retrying; 3 when a bounded
run (``--decisions N`` or ``[control] decisions``) ends without one ACTION from the server (the
line says why: unreachable, lost, every answer late). A server that cannot be reached is
retried for as long as the run goes on; a stop signal ends the process by that signal.

Also the starter pieces of the device commands: a commented ``device.toml`` (``device_toml``)
and one frame from any capture source (``open_capture``, ``capture_screenshot``).
"""

from __future__ import annotations

import asyncio
import faulthandler
import functools
import json
import logging
import os
import signal
import ssl
import sys
import threading
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from types import FrameType

from bridge import BundleClaim, Connection, Endpoint, get_transport
from device.actuate import ActionSink, open_sink
from device.capture.emulated import open_emulated
from device.capture.source import SOURCE_ALIASES, FrameSource, NoSignal
from device.capture.source import open_source as open_capture_source
from device.config import DEVICE_TRANSPORTS, DeviceConfig, load_device_config
from device.metrics import LiveMetrics
from device.runtime import DeviceRuntime, Fallback
from device.systemd import notify
from shaders.bundle import Bundle
from shaders.encoder_file import bundle_encoder_hash
from shaders.preprocess import CropWindow

log = logging.getLogger(__name__)

EXIT_REFUSED = 2
"""A settings mistake or a refusal no retry mends (the CLI's one-line error status)."""
EXIT_NO_DECISION = 3
"""A bounded run ended without a single ACTION from the policy server."""

#: The signals after which `device run` releases every key before it goes: systemctl stop
#: (SIGTERM), Ctrl-C (SIGINT) and the watchdog (SIGABRT). SIGKILL cannot be caught; the
#: unit's ExecStopPost (`python3 -m device.hid.release`) writes the zero reports then.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGABRT)


def open_source(cfg: DeviceConfig) -> FrameSource:
    """The capture plug-in named by ``[capture] type``."""
    return open_capture_source(cfg.capture)


def crop_rule(cfg: DeviceConfig):
    """The crop for a frame of (height, width): ``[capture] crop`` where it fits the frame,
    else (after a mode change to a smaller size) the whole frame."""
    window = cfg.capture.crop

    def rule(height: int, width: int) -> CropWindow | None:
        if window is None:
            return None
        x, y, w, h = window
        if x + w <= width and y + h <= height:
            return CropWindow(x, y, w, h)
        log.warning("[capture] crop = %s does not fit a %dx%d frame; encoding the whole frame",
                    window, width, height)
        return None

    return rule


def bundle_claim(bundle: Bundle) -> BundleClaim | None:
    """What the device's HELLO announces of ``bundle``: its encoder hash and profile (None
    for a bundle without a weights file, whose hash cannot be known)."""
    digest = bundle_encoder_hash(bundle.manifest)
    return None if digest is None else BundleClaim(digest, str(bundle.manifest["profile"]))


def server_connector(cfg: DeviceConfig, *, insecure_permissions: bool = False,
                     bundle: BundleClaim | None = None) -> Callable[[], Awaitable[Connection]]:
    """How the run loop (re)connects to ``[server]``: its transport, looked up by name in
    the registry (``bridge.transports``), with the endpoint and credentials the config
    gives, announcing ``bundle`` (the encoder bundle, `bundle_claim`) in its HELLO.
    ``insecure_permissions`` accepts a key or seed file that others may read."""
    s = cfg.server
    transport = get_transport(s.transport, "[server] transport", among=DEVICE_TRANSPORTS)
    hub = None
    if transport.reaches == "hub":
        from bridge.nats_transport import NexusEndpoint

        hub = NexusEndpoint(tuple((s.hub or "").split(",")), s.policy, s.hub_seed_file or "",
                            s.hub_ca_file, insecure_permissions=insecure_permissions)
    context = ssl.create_default_context() if s.tls and transport.tls else None
    endpoint = Endpoint(s.host, s.port, hub=hub, ssl_context=context,
                        server_hostname=s.server_hostname, bundle=bundle)
    transport.check(endpoint)
    key = cfg.key(insecure_permissions=insecure_permissions) if transport.keys else None
    return functools.partial(transport.connect, endpoint, device_id=s.device_id, key=key)


def build_runtime(cfg: DeviceConfig, *, insecure_permissions: bool = False) -> DeviceRuntime:
    """The run loop of a device config: its source, encoder, sink and server.
    ``insecure_permissions`` accepts a key or seed file that others may read."""
    from device.executors import open_bundle_executor

    bundle = Bundle.load(cfg.encoder.bundle) if cfg.encoder.mode == "split" else None
    encoder = (open_bundle_executor(bundle, cfg.encoder.executor,
                                    renderer=cfg.encoder.renderer)
               if bundle is not None else None)
    connect = server_connector(cfg, insecure_permissions=insecure_permissions,
                               bundle=bundle_claim(bundle) if bundle is not None else None)
    fallback = Fallback(cfg.control.fallback, noop_action=cfg.control.noop_action)
    source = open_source(cfg)
    try:
        sink = open_sink(cfg)
    except BaseException:
        source.close()
        raise
    return DeviceRuntime(source, encoder, sink, connect,
                         deadline_s=cfg.control.deadline_ms / 1e3, fallback=fallback,
                         crop=crop_rule(cfg),
                         crop_check=cfg.capture.crop is not None and cfg.capture.crop_check,
                         skip_repeats_s=cfg.control.skip_repeats_ms / 1e3)


class _Stopped(BaseException):
    """A stop signal arrived where no run loop task can be cancelled; unwinds at once."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _ReleaseOnSignal:
    """While installed: a stop signal releases every key at once (even with the event loop
    busy), then cancels the run loop's task (see `attach`), which stops at its next await:
    the decision in progress is never torn between its send and its count, and the
    connection closes cleanly. Before the task runs, or at a second signal while it still
    runs (a loop that never reaches an await), it unwinds at once; once it is over, a signal
    only releases."""

    def __init__(self, sink: ActionSink) -> None:
        self.sink = sink
        self.signum: int | None = None
        self._previous: dict[int, object] = {}
        self._task: asyncio.Task | None = None

    def attach(self, task: asyncio.Task) -> None:
        """The task a stop signal cancels."""
        self._task = task

    def __enter__(self) -> _ReleaseOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.sink.release_all()
        first = self.signum is None
        if first:
            self.signum = signum
        task = self._task
        if task is not None and task.done():
            return  # the loop is over; what is left is the release and close that follow
        if first and task is not None:
            task.get_loop().call_soon_threadsafe(task.cancel)
            return
        raise _Stopped(signum)

    def __exit__(self, *exc: object) -> None:
        outside_python = False
        for sig, handler in self._previous.items():
            # None: the handler was installed outside Python (faulthandler's, for SIGABRT,
            # under PYTHONFAULTHANDLER or -X faulthandler), which signal cannot put back
            outside_python |= handler is None
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # type: ignore[arg-type]
        if outside_python and faulthandler.is_enabled():
            faulthandler.enable(all_threads=True)  # reinstalls its handlers

    def die_as_signalled(self) -> None:
        """End the process by the signal that stopped it (what systemd and shells expect)."""
        if self.signum is not None:
            sys.stdout.flush()
            sys.stderr.flush()
            signal.signal(self.signum, signal.SIG_DFL)
            os.kill(os.getpid(), self.signum)


def run_device(config_path: str, decisions: int | None = None, metrics: str | None = None,
               metrics_interval_s: float = 0.5, *, insecure_permissions: bool = False,
               thumbnail_every_s: float = 0.0) -> int:
    """`pinfactory device run`: run the loop until ``decisions`` (or the config's) are made or
    a stop signal; every key is released on every way out, an exception included. With
    ``metrics``, a live record (`device.metrics`) is appended to that file every
    ``metrics_interval_s``. Returns the exit status (the module docstring): a refusal raises
    ``ServerRefused`` (the CLI's one line, status 2); a bounded run without one ACTION prints
    its summary, then one line, and returns ``EXIT_NO_DECISION``."""
    cfg = load_device_config(config_path)
    runtime = build_runtime(cfg, insecure_permissions=insecure_permissions)
    limit = decisions if decisions is not None else (cfg.control.decisions or None)
    live = (LiveMetrics.to_file(runtime, cfg.server.device_id, metrics, metrics_interval_s,
                                thumbnail_every_s=thumbnail_every_s)
            if metrics else None)

    async def main() -> None:
        stop.attach(asyncio.current_task())
        try:
            try:
                await runtime.connect_first(timeout=5.0)
            except asyncio.TimeoutError:
                log.warning("policy server not reachable yet (%s); starting on the fallback",
                            runtime.last_problem)
            notify("READY=1")
            # The signal's flag as well as its cancel: Python 3.11's wait_for can swallow a
            # cancel that lands as its inner future finishes.
            while stop.signum is None and (limit is None or runtime.stats.decisions < limit):
                await runtime.step()
                notify("WATCHDOG=1")
                if live is not None:
                    live.tick()
        finally:
            await runtime.close()

    stop = _ReleaseOnSignal(runtime.sink)
    try:
        with stop:
            try:
                asyncio.run(main())
            except (KeyboardInterrupt, _Stopped):
                pass
            except asyncio.CancelledError:
                if stop.signum is None:
                    raise
    finally:
        runtime.sink.release_all()  # also after an exception, and if close never ran
        runtime.sink.close()
        runtime.source.close()
        if live is not None:
            live.close()
        notify("STOPPING=1")
    print(json.dumps({**runtime.stats.summary(), "sink": runtime.sink.counters()}))
    stop.die_as_signalled()
    stats = runtime.stats
    if limit and stats.decisions and not stats.actions:
        sys.stdout.flush()
        print(f"pinfactory device run: error: no decision from the policy server: all "
              f"{stats.decisions} decisions used the fallback ({runtime.fallback.kind}); last: "
              f"{runtime.last_problem or 'no connection'}", file=sys.stderr)
        return EXIT_NO_DECISION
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
# A software GL renderer (llvmpipe) for a GPU profile's bundle: "gpu" refuses it, "any"
# runs it, "auto" refuses it on the profile's own board (a Pi, a Jetson); docs/gpu.md.
# renderer = {encoder_renderer}

# Where frames come from: "v4l2" (an HDMI/DP-to-CSI bridge or UVC dongle), "x11", "files"
# (image files; "images" is the old name) or "emulated" (a test pattern).
[capture]
type = {capture_type}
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

# Where actions go: "hid" (the USB gadget's report node), "can" (frames on the [can] bus)
# or "log" (print them).
[actuator]
type = {actuator_type}
# "keys", "nudge", "absolute" or "chord".
# mapping = {actuator_mapping}
# "absolute" only: "click" or "drag" the left button with a third action value.
# button = {actuator_button}
# The gadget node is the /dev/hidgN of the mapping's function in [gadget] functions order;
# set node = "/dev/hidgN" (or an emulated node's path) to write elsewhere.

# The USB gadget's [gadget] table, read by `pinfactory firmware setup`, may share this file;
# see firmware/device.example.toml.
"""


def _toml(value: object) -> str:
    # JSON booleans, numbers, strings and lists of strings are valid TOML values
    return json.dumps(value)


def device_toml(settings: Mapping[str, Mapping[str, object]] | None = None) -> str:
    """A commented run-loop ``device.toml``; ``load_device_config`` reads it as written.

    ``settings`` gives values by table and key (``{"server": {"port": 7700}}``); every other
    key shows the schema's default. ``[capture] paths`` makes the capture type ``"files"``.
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
        capture["type"] = "files"
    if capture["type"] in ("files", "images") and not capture["paths"]:
        raise ValueError(f"[capture] type = {capture['type']!r} needs at least one image "
                         "path")
    lines = {"v4l2": f"device = {_toml(capture['device'])}\n"
                     "# The mode to ask the device for, WIDTHxHEIGHT@HZ.\n"
                     "# mode = \"1280x720@30\"",
             "x11": f"# The X display to grab.\ndisplay = {_toml(capture['display'])}",
             "images": f"# Image files, played in order, looping.\npaths = "
                       f"{_toml(capture['paths'])}",
             "emulated": "# The emulated display, WIDTHxHEIGHT@HZ.\n# mode = \"640x480@60\""}
    lines["files"] = lines["images"]
    if capture["type"] not in lines:
        raise ValueError(f"[capture] type = {capture['type']!r}: must be one of "
                         f"{', '.join(lines)}")
    shown = {f"{table}_{key}": _toml(value) for table, values in tables.items()
             for key, value in values.items()}
    key_file = tables["server"]["key_file"]
    key_file_line = (f"key_file = {_toml(key_file)}" if key_file is not None
                     else '# key_file = "/etc/pinfactory/device.key"')
    return DEVICE_TOML.format(capture_lines=lines[str(capture["type"])],
                              key_file_line=key_file_line, **shown)


def open_capture(source: str, *, images: list[str] | None = None, display: str = ":0",
                 capture_device: str = "/dev/video0", mode: str | None = None) -> FrameSource:
    """A capture source by name: ``emulated`` (a test pattern), ``files``/``images``, ``x11``
    or ``v4l2``, as the run loop opens it (the emulated one without waiting for refreshes)."""
    if SOURCE_ALIASES.get(source, source) == "files" and not images:
        raise ValueError(f"--source {source} needs image files (--images PATH...)")
    capture = DeviceConfig().capture
    capture.type = source
    capture.paths = list(images or [])
    capture.display = display
    capture.device = capture_device
    capture.mode = mode
    try:
        if source == "emulated":
            return open_emulated(capture, realtime=False)
        return open_capture_source(capture)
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
