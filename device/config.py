"""The device's TOML config: one file (/etc/pinfactory/device.toml) for the run loop, the USB
gadget and the CAN sink.

    [server]   the policy server: host, port, device_id, key_file (hex key), tls
    [encoder]  bundle, executor ("gl" | "numpy"), mode ("split" | "server-only"),
               renderer ("auto" | "gpu" | "any")
    [capture]  type ("emulated" | "v4l2" | "x11" | "files"), device, display, paths, mode,
               fps, crop, crop_check
    [control]  deadline_ms, fallback ("hold" | "noop"), noop_action, decisions (0: forever),
               skip_repeats_ms
    [actuator] type ("hid" | "can" | "log"), mapping ("keys" | "nudge" | "absolute" | "chord"),
               button, node, tap_ms
    [gadget]   the USB identity and functions (device.usb.identity), read by the firmware
    [can]      the CAN sink's bus and frames (device.can_sink)

Every table and key is declared once, with :func:`device.schema.setting` (the run loop's here,
[gadget] and [can] beside their code); docs/config.md is generated from these declarations.
``[capture] type`` and ``[actuator] type`` pick a plug-in from the registries in
:mod:`device.capture.source` and :mod:`device.actuate`.
The whole file is checked whichever part reads it, so a typo'd table or key anywhere is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge import transports
from bridge.registry import Names
from bridge.secure_files import read_private
from bridge.transports import transport_names
from device.entry_points import resolve
from device.schema import (
    Bool,
    ConfigError,
    Deferred,
    Float,
    Int,
    List,
    Schema,
    Str,
    check_object,
    load,
    setting,
    table_of,
)
from device.usb.identity import GADGET_TABLE, GadgetConfig, GadgetConfigError

#: ``[server] transport``: the registered transports a device reaches by host and port or
#: through a hub (``bridge.transports``; this table has no socket path), plug-ins included.
DEVICE_TRANSPORTS = transport_names(reaches=("host", "hub"))
#: ``[actuator] type``: the sink plug-ins registered now (``device.actuate.SINKS``).
SINK_TYPES = Names(lambda: resolve("device.actuate:SINKS"))


@dataclass
class ServerSection:
    """The policy server the device connects to."""

    host: str = setting("127.0.0.1", Str(min_len=1), "host name or address of the server")
    port: int = setting(7600, Int(1, 65535), "TCP port of the server")
    device_id: str = setting("device", Str(min_len=1), "the name this device gives in HELLO")
    key_file: str | None = setting(None, Str(min_len=1),
                                   "file holding this device's key as hex; unset: no auth")
    tls: bool = setting(False, Bool(), "connect with TLS")
    server_hostname: str | None = setting(None, Str(min_len=1),
                                          "name to check the TLS certificate against")
    transport: str = setting("tcp", Str(DEVICE_TRANSPORTS),  # type: ignore[arg-type]
                             "tcp, udp: connect to host:port; nexus: through the NEXUS hub; "
                             "or a plug-in of bridge.transports")
    hub: str | None = setting(None, Str(min_len=1), "nexus: the hub's nats:// or tls:// URLs, "
                              "comma-separated")
    hub_seed_file: str | None = setting(None, Str(min_len=1),
                                        "nexus: this device's NKey seed file")
    hub_ca_file: str | None = setting(None, Str(min_len=1),
                                      "nexus: CA certificate of the hub's TLS certificate")
    policy: str = setting("default", Str(min_len=1), "nexus: the policy served to this device")


@dataclass
class EncoderSection:
    """The MiniConv encoder run on the device."""

    bundle: str = setting("/opt/pinfactory/bundle", Str(min_len=1), "encoder bundle directory")
    executor: str = setting("gl", Str(("gl", "numpy")), "GLES shaders or the numpy reference")
    mode: str = setting("split", Str(("split", "server-only")),
                        "split: send features; server-only: send frames to the server")
    renderer: str = setting("auto", Str(("auto", "gpu", "any")),
                            "executor = \"gl\": gpu refuses a software renderer (llvmpipe) "
                            "for a GPU profile's bundle; any runs on whatever renders; auto: "
                            "gpu on the profile's own board (a Raspberry Pi, a Jetson, by "
                            "/proc/device-tree/model), any elsewhere (CI, a laptop)")


@dataclass
class CaptureSection:
    """Where frames come from."""

    type: str = setting("v4l2", Str(("emulated", "v4l2", "x11", "files", "images")),
                        "capture plug-in; \"images\" is the old name of \"files\"")
    device: str = setting("/dev/pinfactory/capture", Str(min_len=1), "V4L2 device node")
    control: str | None = setting(None, Str(min_len=1),
                                  "V4L2 node for the EDID, DV timings and source-change events "
                                  "(a media-controller driver such as bcm2835-unicam: the "
                                  "bridge's /dev/v4l-subdevN, and the media pipeline from it "
                                  "to device is set up with media-ctl); unset: "
                                  "/dev/pinfactory/capture-control when it exists (the "
                                  "image's udev link to a TC358743), else the capture node")
    display: str = setting(":0", Str(min_len=1), "X display (type = \"x11\")")
    paths: list[str] = setting([], List(Str(min_len=1)), "image files (type = \"files\")")
    mode: str | None = setting(None, Str(min_len=1),
                               "WIDTHxHEIGHT[@FPS]: the V4L2 mode (unset: the device's) or the "
                               "emulated display (unset: 640x480@60)")
    fps: float = setting(30.0, Float(0, 1000, lo_open=True),
                         "frames per second of type = \"files\" and \"x11\" (x11: 1..240)")
    crop: list[int] | None = setting(None, List(Int(0), 4),
                                     "[x, y, width, height] of the screen to encode")
    crop_check: bool = setting(True, Bool(),
                               "with a crop: check its border every few frames; a moved "
                               "window pauses decisions until it is found again within "
                               "64 px and the crop follows it")


@dataclass
class ControlSection:
    """Deadlines and the local fallback."""

    deadline_ms: float = setting(100.0, Float(0, 60_000, lo_open=True),
                                 "how long to wait for the server's action")
    fallback: str = setting("hold", Str(("hold", "noop")),
                            "on a missed deadline: hold the last action or send noop_action")
    noop_action: int = setting(0, Int(0), "the action sent by fallback = \"noop\"")
    decisions: int = setting(0, Int(0), "stop after this many decisions; 0: run forever")
    skip_repeats_ms: float = setting(0.0, Float(0, 60_000),
                                     "for a host that waits for each key (a turn-based game): "
                                     "a frame byte for byte the last one decided on is not "
                                     "decided on, for up to this long after that decision, "
                                     "so a picture that has not caught up with the last key "
                                     "does not press again; 0: decide on every frame")


@dataclass
class ActuatorSection:
    """Where actions go."""

    type: str = setting("hid", Str(SINK_TYPES),  # type: ignore[arg-type]
                        "sink plug-in: HID gadget reports, CAN frames ([can]), log lines or "
                        "one registered with device.actuate.register_sink")
    mapping: str = setting("keys", Str(("keys", "nudge", "absolute", "chord")),
                           "action to HID report mapping")
    button: str = setting("none", Str(("none", "click", "drag")),
                          "mapping = \"absolute\": a third action value clicks the left button "
                          "or holds it (drag)")
    node: str | None = setting(None, Str(min_len=1),
                               "HID gadget node; unset: the /dev/hidgN of the mapping's function "
                               "in [gadget] functions order")
    tap_ms: float = setting(33.3, Float(0, 1000),
                            "how long a tap (a key or button pressed and released by one action) "
                            "is held before its release, so a host that reads input once a "
                            "frame sees it; default two frames at 60 Hz; 0: back to back")


_SECTIONS = {"server": ServerSection, "encoder": EncoderSection, "capture": CaptureSection,
             "control": ControlSection, "actuator": ActuatorSection}


@dataclass
class DeviceConfig:
    """The whole device.toml: run-loop sections, and the optional [gadget] and [can]."""

    server: ServerSection = setting(kind=table_of(ServerSection), factory=ServerSection)
    encoder: EncoderSection = setting(kind=table_of(EncoderSection), factory=EncoderSection)
    capture: CaptureSection = setting(kind=table_of(CaptureSection), factory=CaptureSection)
    control: ControlSection = setting(kind=table_of(ControlSection), factory=ControlSection)
    actuator: ActuatorSection = setting(kind=table_of(ActuatorSection), factory=ActuatorSection)
    gadget: GadgetConfig | None = setting(None, GADGET_TABLE)
    can: Any = setting(None, Deferred("device.can_sink:CAN_TABLE"))  # a CanSinkConfig

    def __post_init__(self) -> None:
        s = self.server
        transport = transports.TRANSPORTS.get(s.transport)  # an unknown one: refused in use
        if transport is not None and transport.reaches == "hub" and not (
                s.hub and s.hub_seed_file):
            raise ValueError(f"[server] transport = {s.transport!r} needs hub (the hub's URL) "
                             "and hub_seed_file (this device's NKey seed)")
        if s.tls and transport is not None and transport.reaches == "host" and not transport.tls:
            raise ValueError(f"[server] tls = true: transport = {s.transport!r} carries no TLS "
                             f"(TLS: {', '.join(transport_names(reaches=('host',), tls=True))})")
        a = self.actuator
        if a.type == "can" and self.can is None:
            raise ValueError("[actuator] type = 'can' needs a [can] table (bus and frames)")
        if a.button != "none" and a.mapping != "absolute":
            raise ValueError(f"[actuator] button = {a.button!r}: only for mapping = 'absolute' "
                             f"(mapping is {a.mapping!r})")
        if a.type == "hid" and a.node is None:
            self.hid_node()  # the mapping's function must be in the gadget

    def gadget_or_default(self) -> GadgetConfig:
        """[gadget], or the default gadget when the file has none."""
        return self.gadget if self.gadget is not None else GadgetConfig()

    def hid_node(self) -> str:
        """The node the HID sink writes: ``[actuator] node``, or the ``/dev/hidgN`` of the
        mapping's function in the gadget's function order."""
        if self.actuator.node is not None:
            return self.actuator.node
        from device.hid.gadget import gadget_node
        from device.hid.mapping import MAPPINGS

        function = MAPPINGS[self.actuator.mapping].function
        try:
            return gadget_node(self.gadget_or_default(), function)
        except ValueError as exc:
            raise ValueError(f"[actuator] mapping = {self.actuator.mapping!r}: {exc}") from None

    def validate(self) -> None:
        """Check a config built in code as loading checks a file (ConfigError otherwise)."""
        for name in _SECTIONS:
            check_object(_TABLE.key(name).kind, getattr(self, name), [name])  # type: ignore[arg-type]

    def key(self, *, insecure_permissions: bool = False) -> bytes | None:
        """The device key from `key_file` (hex), or None for an open server. A key file with
        group or world bits is refused in one line unless ``insecure_permissions``."""
        if not self.server.key_file:
            return None
        path = Path(self.server.key_file)
        try:
            text = read_private(path, what="[server] key_file",
                                insecure_ok=insecure_permissions)
        except FileNotFoundError:
            raise FileNotFoundError(f"[server] key_file = {path}: not found") from None
        try:
            return bytes.fromhex(text.decode().strip())
        except ValueError:
            raise ValueError(f"[server] key_file = {path}: must hold the key as hex") from None


_TABLE = table_of(DeviceConfig)

DEVICE_SCHEMA = Schema(
    "device", _TABLE,
    "The edge device's `/etc/pinfactory/device.toml`: the run loop (`pinfactory device run`), "
    "the USB gadget (`pinfactory firmware setup`) and the CAN sink read their tables of this "
    "one file. Every table is optional; a table or key not listed here is an error."
)


def load_device_config(path: str | Path) -> DeviceConfig:
    """Read and check a device TOML file; ConfigError naming the file, table.key and value."""
    return load(DEVICE_SCHEMA, path)


def load_gadget_config(path: str | Path) -> GadgetConfig:
    """The ``[gadget]`` table of a device TOML file, or the default gadget if it has none.

    The whole file is checked. A file without ``[gadget]`` (such as the one
    ``pinfactory device init-config`` writes) gives the schema's defaults, as
    ``DeviceConfig.gadget_or_default`` does for the run loop.
    """
    try:
        return load_device_config(path).gadget_or_default()
    except GadgetConfigError:
        raise
    except ConfigError as e:
        raise GadgetConfigError(str(e)) from None
