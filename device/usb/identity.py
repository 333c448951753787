"""The gadget's USB identity and function list: the config schema ``firmware`` and the pyusb
emulated backend both read.

Limits enforced (all checked before anything is written anywhere):

* ``report_desc`` at most :data:`REPORT_DESC_MAX` = 4096 bytes: f_hid's configfs store
  rejects anything over ``PAGE_SIZE`` with ``ENOSPC`` (4 KiB pages on the Pi's arm64 kernel).
* ``report_length`` at most :data:`REPORT_LENGTH_MAX` = 64 bytes: it becomes the interrupt
  endpoint's wMaxPacketSize, and 64 is the full-speed maximum, so the gadget also works when
  the host port only negotiates full speed.
* USB strings at most 126 characters (a string descriptor's bLength is one byte).
"""

from __future__ import annotations

import hashlib
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from device.hid.descriptors import HidFunction, hid_function

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPORT_DESC_MAX = 4096
REPORT_LENGTH_MAX = 64
STRING_MAX = 126
MAX_POWER_MA_MAX = 500
NCM = "ncm"
#: Linux Foundation / "Multifunction Composite Gadget", the usual id pair for configfs gadgets.
DEFAULT_VENDOR_ID, DEFAULT_PRODUCT_ID = 0x1D6B, 0x0104
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class GadgetConfigError(ValueError):
    """A gadget config that must not be applied."""


@dataclass(frozen=True)
class GadgetConfig:
    """Identity, strings and functions of the composite gadget.

    ``functions`` lists HID function names (see :mod:`device.hid.descriptors`) and ``"ncm"``;
    HID functions become ``hid.usb0``, ``hid.usb1``, ... (so ``/dev/hidg0``...) in list order.
    ``bcd_device`` is the firmware version in BCD (0x0102 is "1.02").
    """

    name: str = "pinfactory"
    vendor_id: int = DEFAULT_VENDOR_ID
    product_id: int = DEFAULT_PRODUCT_ID
    bcd_device: int = 0x0100
    bcd_usb: int = 0x0200
    manufacturer: str = "pinfactory"
    product: str = "pinfactory edge device"
    serial: str = "0000000000000001"
    configuration: str = "pinfactory HID+NCM"
    max_power_ma: int = 250
    functions: tuple[str, ...] = ("keyboard", "abs-mouse", "rel-mouse", NCM)
    udc: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.functions, str) or not hasattr(self.functions, "__iter__"):
            raise GadgetConfigError(f"functions={self.functions!r} must be a list of names")
        object.__setattr__(self, "functions", tuple(self.functions))
        self._validate()

    @property
    def firmware_version(self) -> str:
        return bcd_version(self.bcd_device)

    @property
    def hid_functions(self) -> list[tuple[str, HidFunction]]:
        """(configfs instance name, function) for each HID function, in hidgN order."""
        hids = [hid_function(n) for n in self.functions if n != NCM]
        return [(f"hid.usb{i}", f) for i, f in enumerate(hids)]

    @property
    def has_ncm(self) -> bool:
        return NCM in self.functions

    def _validate(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise GadgetConfigError(f"name={self.name!r} must match {_NAME_RE.pattern}")
        for f in ("vendor_id", "product_id"):
            _int_field(f, getattr(self, f), 0x0001, 0xFFFF)
        for f in ("bcd_device", "bcd_usb"):
            v = _int_field(f, getattr(self, f), 0, 0xFFFF)
            if any((v >> s) & 0xF > 9 for s in (0, 4, 8, 12)):
                raise GadgetConfigError(f"{f}=0x{v:04x} is not binary-coded decimal")
        _int_field("max_power_ma", self.max_power_ma, 0, MAX_POWER_MA_MAX)
        for f in ("manufacturer", "product", "serial", "configuration"):
            v = getattr(self, f)
            if not isinstance(v, str) or not 1 <= len(v) <= STRING_MAX or "\n" in v:
                raise GadgetConfigError(f"{f}={v!r} must be one line of 1..{STRING_MAX} chars")
        if self.udc is not None and (not isinstance(self.udc, str) or "/" in self.udc):
            raise GadgetConfigError(f"udc={self.udc!r} must be a UDC name such as 3f980000.usb")
        if not self.functions:
            raise GadgetConfigError("functions is empty; name at least one function")
        if len(set(self.functions)) != len(self.functions):
            raise GadgetConfigError(f"functions={list(self.functions)} lists a name twice")
        for n in self.functions:
            if n == NCM:
                continue
            try:
                check_hid_function(hid_function(n))
            except ValueError as e:
                raise GadgetConfigError(f"functions: {e}") from None


def check_hid_function(f: HidFunction) -> None:
    """Raise GadgetConfigError if ``f`` exceeds what f_hid and the endpoint accept."""
    if len(f.report_desc) > REPORT_DESC_MAX:
        raise GadgetConfigError(
            f"{f.name}: report_desc is {len(f.report_desc)} bytes, limit {REPORT_DESC_MAX}"
        )
    if not 1 <= f.report_length <= REPORT_LENGTH_MAX:
        raise GadgetConfigError(
            f"{f.name}: report_length={f.report_length} out of range 1..{REPORT_LENGTH_MAX}"
        )


def _int_field(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise GadgetConfigError(f"{name}={value!r} out of range 0x{lo:04x}..0x{hi:04x}")
    return value


def bcd_version(bcd: int) -> str:
    """0x0102 -> "1.02"."""
    return f"{bcd >> 8:x}.{bcd & 0xFF:02x}"


def ncm_macs(serial: str) -> tuple[str, str]:
    """(host_addr, dev_addr) for the NCM function, stable for a given serial.

    Locally administered unicast addresses (first octet ``x2``), so they never collide with
    vendor-assigned ones, and different for host and device sides.
    """

    def mac(role: str) -> str:
        b = bytearray(hashlib.sha256(f"pinfactory-ncm-{role}:{serial}".encode()).digest()[:6])
        b[0] = (b[0] & 0xFC) | 0x02
        return ":".join(f"{x:02x}" for x in b)

    return mac("host"), mac("dev")


def gadget_config_from_mapping(table: Mapping[str, Any]) -> GadgetConfig:
    """Build a config from a TOML ``[gadget]`` table; unknown keys are errors."""
    known = {f.name for f in fields(GadgetConfig)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise GadgetConfigError(f"unknown gadget keys {unknown}; known: {sorted(known)}")
    return GadgetConfig(**table)


def load_gadget_config(path: str | Path) -> GadgetConfig:
    """Read the ``[gadget]`` table of a device TOML file (other tables are ignored here)."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise GadgetConfigError(f"{path}: {e}") from None
    table = doc.get("gadget")
    if not isinstance(table, dict):
        raise GadgetConfigError(f"{path}: no [gadget] table")
    try:
        return gadget_config_from_mapping(table)
    except GadgetConfigError as e:
        raise GadgetConfigError(f"{path}: {e}") from None
