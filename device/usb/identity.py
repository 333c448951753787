"""The gadget's USB identity and function list: the config schema ``firmware`` and the pyusb
emulated backend both read.

Limits enforced (all checked before anything is written anywhere):

* ``report_desc`` at most :data:`REPORT_DESC_MAX` = 4096 bytes: f_hid's configfs store
  rejects anything over ``PAGE_SIZE`` with ``ENOSPC`` (4 KiB pages on the Pi's arm64 kernel).
* ``report_length`` at most :data:`REPORT_LENGTH_MAX` = 64 bytes: it becomes the interrupt
  endpoint's wMaxPacketSize, and 64 is the full-speed maximum, so the gadget also works when
  the host port only negotiates full speed.
* USB strings at most 126 characters (a string descriptor's bLength is one byte).
* ``max_power_ma`` at most :data:`MAX_POWER_MA_MAX` = 500 mA: the most a USB 2.0 port
  grants; the composite driver sends bMaxPower in 2 mA units and caps it at 250 below
  SuperSpeed (``encode_bMaxPower`` in drivers/usb/gadget/composite.c).

The serial number, unless ``[gadget] serial`` sets one, is this machine's: the SoC's serial
from the device tree (the Pi's firmware fills in ``/serial-number``), else the ``Serial``
line of ``/proc/cpuinfo``, else one derived from ``/etc/machine-id`` (:func:`default_serial`).
So every device has its own USB serial and, through :func:`ncm_macs`, its own NCM MAC
addresses, with no per-device config.
"""

from __future__ import annotations

import hashlib
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from device.hid.descriptors import HID_FUNCTIONS, HidFunction, hid_function
from device.schema import ConfigError, Int, List, Str, check_object, setting, table_of

log = logging.getLogger(__name__)

REPORT_DESC_MAX = 4096
REPORT_LENGTH_MAX = 64
STRING_MAX = 126
MAX_POWER_MA_MAX = 500
NCM = "ncm"
#: Linux Foundation / "Multifunction Composite Gadget", the usual id pair for configfs gadgets.
DEFAULT_VENDOR_ID, DEFAULT_PRODUCT_ID = 0x1D6B, 0x0104
_ID, _BCD = Int(0x0001, 0xFFFF, hex=True), Int(0, 0xFFFF, hex=True)
_USB_STRING = Str(min_len=1, max_len=STRING_MAX)
#: Where the SoC's serial number is read, first found wins: the device tree's root
#: ``serial-number`` property (set by the Raspberry Pi firmware, also under the upstream
#: kernel), then ``/proc/cpuinfo`` (a ``Serial`` line on Raspberry Pi kernels).
DT_SERIAL_PATHS = ("/sys/firmware/devicetree/base/serial-number",
                   "/proc/device-tree/serial-number")  # fmt: skip
CPUINFO_PATH = "/proc/cpuinfo"
MACHINE_ID_PATH = "/etc/machine-id"
#: Only when the machine has no SoC serial and no machine id (never on the device image).
FALLBACK_SERIAL = "0000000000000001"
_CPUINFO_SERIAL = re.compile(r"^Serial\s*:\s*([0-9A-Za-z]+)\s*$", re.MULTILINE)


class GadgetConfigError(ConfigError):
    """A gadget config that must not be applied."""


@dataclass(frozen=True)
class GadgetConfig:
    """Identity, strings and functions of the composite gadget.

    ``functions`` lists HID function names (see :mod:`device.hid.descriptors`) and ``"ncm"``;
    HID functions become ``hid.usb0``, ``hid.usb1``, ... (so ``/dev/hidg0``...) in list order.
    ``bcd_device`` is the firmware version in BCD (0x0102 is "1.02").
    """

    name: str = setting("pinfactory", Str(pattern=r"[A-Za-z0-9_.-]{1,64}",
                                            hint="a name of 1..64 A-Z, a-z, 0-9, '_', '.', '-'"),
                        "configfs gadget directory name")
    vendor_id: int = setting(DEFAULT_VENDOR_ID, _ID, "USB idVendor")
    product_id: int = setting(DEFAULT_PRODUCT_ID, _ID, "USB idProduct")
    # Windows remembers per idVendor, idProduct and bcdDevice whether a device has Microsoft
    # OS descriptors: one that saw an earlier gadget asks again only for a new bcdDevice.
    bcd_device: int = setting(0x0100, _BCD, "firmware version in BCD (0x0102 is 1.02)")
    bcd_usb: int = setting(0x0200, _BCD, "USB version in BCD")
    manufacturer: str = setting("pinfactory", _USB_STRING, "manufacturer string (one line)")
    product: str = setting("pinfactory edge device", _USB_STRING, "product string (one line)")
    serial: str | None = setting(None, _USB_STRING,
                                 "serial number string (one line); unset: the SoC's serial "
                                 "(device tree, else /proc/cpuinfo), else from /etc/machine-id")
    configuration: str = setting("pinfactory HID+NCM", _USB_STRING,
                                 "configuration string (one line)")
    # A Zero 2 W under load with the HDMI bridge can draw more than 250 mA; declaring
    # the USB 2.0 maximum lets a host that cannot supply it refuse the configuration, not brown out.
    max_power_ma: int = setting(500, Int(0, MAX_POWER_MA_MAX), "bMaxPower in mA")
    functions: tuple[str, ...] = setting(
        ("keyboard", "abs-mouse", "rel-mouse", NCM),
        List(Str(tuple(f.name for f in HID_FUNCTIONS) + (NCM,))),
        "functions in order; HID ones become /dev/hidg0, /dev/hidg1, ...",
    )
    udc: str | None = setting(None, Str(pattern=r"[^/]+"),
                              "USB device controller; unset: the first in /sys/class/udc")

    def __post_init__(self) -> None:
        if isinstance(self.functions, str) or not hasattr(self.functions, "__iter__"):
            raise GadgetConfigError(f"functions={self.functions!r} must be a list of names")
        object.__setattr__(self, "functions", tuple(self.functions))
        if self.serial is None:
            object.__setattr__(self, "serial", default_serial())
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

    @property
    def serial_number(self) -> str:
        """The serial string sent to the host (``serial``, resolved when unset)."""
        assert self.serial is not None  # __post_init__ resolved it
        return self.serial

    def _validate(self) -> None:
        check_object(GADGET_TABLE, self, ["gadget"])
        for f in ("bcd_device", "bcd_usb"):
            v = getattr(self, f)
            if any((v >> s) & 0xF > 9 for s in (0, 4, 8, 12)):
                raise GadgetConfigError(f"{f}=0x{v:04x} is not binary-coded decimal")
        for f in ("manufacturer", "product", "serial", "configuration"):
            if "\n" in getattr(self, f):
                raise GadgetConfigError(f"{f}={getattr(self, f)!r} must be one line")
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


def _read(path: str | Path) -> str | None:
    try:
        return Path(path).read_bytes().decode("ascii", errors="replace")
    except OSError:
        return None


def _usable(serial: str | None) -> str | None:
    """``serial`` stripped of the device tree's NUL and whitespace; None if empty or zero."""
    if serial is None:
        return None
    serial = serial.strip("\x00 \t\r\n")
    if not serial or set(serial) == {"0"} or not serial.isprintable():
        return None
    return serial[:STRING_MAX]


def soc_serial(dt_paths: Sequence[str | Path] = DT_SERIAL_PATHS,
               cpuinfo: str | Path = CPUINFO_PATH) -> str | None:
    """The SoC's serial number (e.g. ``00000000a1b2c3d4`` on a Pi), or None if there is none.

    Read from the device tree's ``serial-number`` (a NUL-terminated string the Raspberry Pi
    firmware writes into the tree it passes to any kernel), else from the ``Serial`` line of
    ``/proc/cpuinfo``. An all-zero value (QEMU, some boards) counts as none.
    """
    for p in dt_paths:
        if found := _usable(_read(p)):
            return found
    text = _read(cpuinfo)
    m = _CPUINFO_SERIAL.search(text) if text else None
    return _usable(m.group(1)) if m else None


def default_serial(dt_paths: Sequence[str | Path] = DT_SERIAL_PATHS,
                   cpuinfo: str | Path = CPUINFO_PATH,
                   machine_id: str | Path = MACHINE_ID_PATH) -> str:
    """This machine's gadget serial: :func:`soc_serial`, else 16 hex digits derived from
    ``/etc/machine-id`` (stable per installation), else :data:`FALLBACK_SERIAL` (logged)."""
    if found := soc_serial(dt_paths, cpuinfo):
        return found
    mid = (_read(machine_id) or "").strip()
    if re.fullmatch(r"[0-9a-f]{32}", mid):
        return hashlib.sha256(f"pinfactory-serial:{mid}".encode()).hexdigest()[:16]
    log.warning("no SoC serial in %s or %s and no %s; using serial %s (set [gadget] serial)",
                ", ".join(map(str, dt_paths)), cpuinfo, machine_id, FALLBACK_SERIAL)
    return FALLBACK_SERIAL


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


#: The ``[gadget]`` table of device.toml.
GADGET_TABLE = table_of(
    GadgetConfig, "The composite USB gadget: identity, strings and functions "
    "(read by `pinfactory firmware setup` and the emulated USB backend)."
)


def gadget_config_from_mapping(table: Mapping[str, Any]) -> GadgetConfig:
    """Build a config from a TOML ``[gadget]`` table; unknown keys are errors."""
    try:
        return GADGET_TABLE.check(table, ["gadget"])
    except GadgetConfigError:
        raise
    except ConfigError as e:
        raise GadgetConfigError(str(e)) from None
