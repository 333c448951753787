"""First boot: hostname, device key and Wi-Fi from ``pinfactory-firstboot.toml``.

``pinfactory-firstboot.service`` runs ``python3 -m firmware.firstboot --config FILE`` once;
the file is on the FAT boot partition so it can be written from any computer. Everything is
validated before anything is written; on success the file is deleted because it holds the
Wi-Fi passphrase and the device key. The passphrase is stored only as its WPA PSK hash.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from device.schema import Key, Schema, Str, Table, check_object, load, setting, table_of

KEY_MIN_BYTES, KEY_MAX_BYTES = 16, 64  # bridge.auth accepts keys of 16 bytes and more
DEVICE_KEY_PATH = "etc/pinfactory/device.key"
WPA_CONF_PATH = "etc/wpa_supplicant/wpa_supplicant-wlan0.conf"
NETWORKD_PATH = "etc/systemd/network/20-wlan0.network"
WPA_UNIT = "lib/systemd/system/wpa_supplicant@.service"
WPA_WANTS = "etc/systemd/system/multi-user.target.wants/wpa_supplicant@wlan0.service"
_HOSTNAME_RE = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")
_COUNTRY_RE = re.compile(r"[A-Z]{2}")
_HEX64_RE = re.compile(r"^[0-9a-fA-F]{64}$")


@dataclass(frozen=True)
class WifiConfig:
    """One WPA2-PSK network. ``psk`` is a passphrase (8..63 ASCII) or a 64-hex-digit PSK."""

    ssid: str = setting(kind=Str(min_len=1), doc="network name, 1..32 bytes")
    psk: str = setting(kind=Str(secret=True), doc="passphrase (8..63 printable ASCII) or 64 "
                       "hex digits; stored only as its WPA PSK hash")
    country: str = setting(kind=Str(pattern=_COUNTRY_RE.pattern,
                                    hint="an ISO 3166 country code like 'GB'"),
                           doc="regulatory domain")

    def __post_init__(self) -> None:
        check_object(WIFI_TABLE, self, ["wifi"])
        if not 1 <= len(self.ssid.encode()) <= 32:
            raise ValueError(f"wifi.ssid={self.ssid!r} must be 1..32 bytes")
        if not (
            _HEX64_RE.match(self.psk)
            or (8 <= len(self.psk) <= 63 and all(32 <= ord(c) < 127 for c in self.psk))
        ):
            raise ValueError("wifi.psk must be 8..63 printable ASCII characters or 64 hex digits")

    def psk_hex(self) -> str:
        """The 256-bit PSK wpa_supplicant derives from the passphrase (IEEE 802.11i H.4)."""
        if _HEX64_RE.match(self.psk):
            return self.psk.lower()
        return hashlib.pbkdf2_hmac("sha1", self.psk.encode(), self.ssid.encode(), 4096, 32).hex()


@dataclass(frozen=True)
class FirstBootConfig:
    """What the first boot applies; ``device_key`` and ``wifi`` are optional."""

    hostname: str
    device_key: bytes | None = None
    wifi: WifiConfig | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.hostname, str) or not _HOSTNAME_RE.match(self.hostname):
            raise ValueError(
                f"hostname={self.hostname!r} must be 1..63 of a-z, 0-9, '-' "
                "(not starting or ending with '-')"
            )
        if self.device_key is not None and not (
            KEY_MIN_BYTES <= len(self.device_key) <= KEY_MAX_BYTES
        ):
            raise ValueError(
                f"device_key is {len(self.device_key)} bytes, "
                f"must be {KEY_MIN_BYTES}..{KEY_MAX_BYTES}"
            )


WIFI_TABLE = table_of(WifiConfig, "One WPA2-PSK network; omit the table for no Wi-Fi.")


def _from_values(hostname: str, device_key: str | None, wifi: WifiConfig | None
                 ) -> FirstBootConfig:
    key = bytes.fromhex(device_key) if device_key is not None else None
    return FirstBootConfig(hostname=hostname, device_key=key, wifi=wifi)


FIRSTBOOT_SCHEMA = Schema(
    "firstboot",
    Table((
        Key("hostname", Str(pattern=_HOSTNAME_RE.pattern,
                            hint="a host name of 1..63 a-z, 0-9, '-' (not first or last)"),
            doc="the device's host name"),
        Key("device_key", Str(pattern=r"([0-9a-fA-F]{2})+", secret=True,
                              hint="an even number of hex digits (16..64 bytes)"),
            None, "per-device key for the HELLO challenge-response; unset: keep the image's"),
        Key("wifi", WIFI_TABLE, None),
    ), make=_from_values),
    "`pinfactory-firstboot.toml` on the boot (FAT) partition: applied once by "
    "`pinfactory-firstboot.service`, then deleted."
)


def config_from_mapping(doc: Mapping[str, Any]) -> FirstBootConfig:
    """Build a config from the parsed TOML document; unknown keys are errors."""
    return FIRSTBOOT_SCHEMA.table.check(doc)


def load_config(path: str | Path) -> FirstBootConfig:
    """Read and validate ``pinfactory-firstboot.toml``; errors name the file."""
    return load(FIRSTBOOT_SCHEMA, path)


def wpa_supplicant_conf(wifi: WifiConfig) -> str:
    """wpa_supplicant config for wlan0, with the hashed PSK only."""
    ssid = wifi.ssid.encode().hex()  # hex form: no quoting issues with any SSID bytes
    return (
        "ctrl_interface=DIR=/run/wpa_supplicant GROUP=netdev\n"
        "update_config=0\n"
        f"country={wifi.country}\n\n"
        "network={\n"
        f"    ssid={ssid}\n"
        f"    psk={wifi.psk_hex()}\n"
        "    key_mgmt=WPA-PSK\n"
        "}\n"
    )


def hosts_with_hostname(hosts: str, hostname: str) -> str:
    """``/etc/hosts`` with its 127.0.1.1 line naming ``hostname`` (added if missing)."""
    lines = [ln for ln in hosts.splitlines() if not ln.startswith("127.0.1.1")]
    lines.append(f"127.0.1.1\t{hostname}")
    return "\n".join(lines) + "\n"


def _write(root: Path, rel: str, data: str | bytes, mode: int = 0o644) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(tmp, mode)
    os.replace(tmp, path)


def apply(config: FirstBootConfig, root: str | Path = "/") -> list[str]:
    """Write the config below ``root``; returns the paths written (relative to root)."""
    root = Path(root)
    written = ["etc/hostname", "etc/hosts"]
    _write(root, "etc/hostname", config.hostname + "\n")
    hosts = root / "etc/hosts"
    _write(root, "etc/hosts", hosts_with_hostname(
        hosts.read_text() if hosts.exists() else "127.0.0.1\tlocalhost\n", config.hostname
    ))  # fmt: skip
    if config.device_key is not None:
        _write(root, DEVICE_KEY_PATH, config.device_key.hex() + "\n", 0o600)
        written.append(DEVICE_KEY_PATH)
    if config.wifi is not None:
        _write(root, WPA_CONF_PATH, wpa_supplicant_conf(config.wifi), 0o600)
        _write(root, NETWORKD_PATH, "[Match]\nName=wlan0\n\n[Network]\nDHCP=yes\n")
        wants = root / WPA_WANTS
        wants.parent.mkdir(parents=True, exist_ok=True)
        if not wants.is_symlink():
            wants.symlink_to("/" + WPA_UNIT)
        written += [WPA_CONF_PATH, NETWORKD_PATH, WPA_WANTS]
    return written


def _activate(config: FirstBootConfig) -> None:
    """On the running device: take the new hostname and start Wi-Fi in this boot."""
    Path("/proc/sys/kernel/hostname").write_text(config.hostname)
    if config.wifi is not None:
        subprocess.run(["systemctl", "daemon-reload"], check=False)
        subprocess.run(
            ["systemctl", "start", "--no-block", "wpa_supplicant@wlan0.service",
             "systemd-networkd.service"],
            check=False,
        )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Apply the first-boot file, then delete it."""
    p = argparse.ArgumentParser(prog="python -m firmware.firstboot", description=__doc__)
    p.add_argument("--config", required=True, help="pinfactory-firstboot.toml")
    p.add_argument("--root", default="/", help="root of the system to configure")
    p.add_argument("--keep", action="store_true", help="do not delete the file afterwards")
    args = p.parse_args(argv)
    try:
        config = load_config(args.config)
        apply(config, args.root)
        if args.root == "/":
            _activate(config)
        if not args.keep:
            os.unlink(args.config)
    except (ValueError, OSError) as e:
        print(f"pinfactory firstboot: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
