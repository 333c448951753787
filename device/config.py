"""The device's TOML config: one file (/etc/pinfactory/device.toml) for the run loop.

    [server]   host, port, device_id, key_file (hex key), tls, server_hostname
    [encoder]  bundle, executor ("gl" | "numpy"), mode ("split" | "server-only")
    [capture]  source ("v4l2" | "x11" | "images"), device, display, paths, mode, fps, crop
    [control]  deadline_ms, fallback ("hold" | "noop"), noop_action, decisions (0: forever)
    [actuator] kind ("hid" | "log"), mapping ("keys" | "nudge" | "absolute" | "chord"), node

Other tables (such as [gadget], read by the firmware) are ignored here.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass
class ServerSection:
    host: str = "127.0.0.1"
    port: int = 7600
    device_id: str = "device"
    key_file: str | None = None
    tls: bool = False
    server_hostname: str | None = None


@dataclass
class EncoderSection:
    bundle: str = "/opt/pinfactory/bundle"
    executor: str = "gl"
    mode: str = "split"


@dataclass
class CaptureSection:
    source: str = "v4l2"
    device: str = "/dev/pinfactory/capture"
    display: str = ":0"
    paths: list[str] = field(default_factory=list)
    mode: str | None = None
    fps: float = 30.0
    crop: list[int] | None = None


@dataclass
class ControlSection:
    deadline_ms: float = 100.0
    fallback: str = "hold"
    noop_action: int = 0
    decisions: int = 0


@dataclass
class ActuatorSection:
    kind: str = "hid"
    mapping: str = "keys"
    node: str = "/dev/hidg0"


CHOICES = {
    ("encoder", "executor"): ("gl", "numpy"),
    ("encoder", "mode"): ("split", "server-only"),
    ("capture", "source"): ("v4l2", "x11", "images"),
    ("control", "fallback"): ("hold", "noop"),
    ("actuator", "kind"): ("hid", "log"),
    ("actuator", "mapping"): ("keys", "nudge", "absolute", "chord"),
}


@dataclass
class DeviceConfig:
    server: ServerSection = field(default_factory=ServerSection)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    capture: CaptureSection = field(default_factory=CaptureSection)
    control: ControlSection = field(default_factory=ControlSection)
    actuator: ActuatorSection = field(default_factory=ActuatorSection)

    def validate(self) -> None:
        for (section, name), allowed in CHOICES.items():
            value = getattr(getattr(self, section), name)
            if value not in allowed:
                raise ValueError(f"[{section}] {name} = {value!r}: must be one of "
                                 f"{', '.join(allowed)}")
        if not 1 <= self.server.port <= 65535:
            raise ValueError(f"[server] port = {self.server.port}: must be in 1..65535")
        if not 0 < self.control.deadline_ms <= 60_000:
            raise ValueError(f"[control] deadline_ms = {self.control.deadline_ms}: must be in "
                             "(0, 60000]")
        if self.control.decisions < 0:
            raise ValueError(f"[control] decisions = {self.control.decisions}: must be >= 0")
        if self.capture.crop is not None and len(self.capture.crop) != 4:
            raise ValueError(f"[capture] crop = {self.capture.crop}: must be [x, y, width, "
                             "height]")

    def key(self) -> bytes | None:
        """The device key from `key_file` (hex), or None for an open server."""
        if not self.server.key_file:
            return None
        path = Path(self.server.key_file)
        try:
            return bytes.fromhex(path.read_text().strip())
        except FileNotFoundError:
            raise FileNotFoundError(f"[server] key_file = {path}: not found") from None
        except ValueError:
            raise ValueError(f"[server] key_file = {path}: must hold the key as hex") from None


def load_device_config(path: str | Path) -> DeviceConfig:
    """Read and validate a device TOML file; unknown keys in known tables are refused."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: device config not found")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML ({exc})") from None
    cfg = DeviceConfig()
    for f in fields(DeviceConfig):
        table: dict[str, Any] = data.get(f.name, {})
        section = getattr(cfg, f.name)
        known = {x.name for x in fields(section)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"{p}: [{f.name}] has unknown keys {unknown}; known: "
                             f"{sorted(known)}")
        for k, v in table.items():
            setattr(section, k, v)
    cfg.validate()
    return cfg
