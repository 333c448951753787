"""``pinfactory devices``: list attached edge devices (serial, firmware version, interfaces).

``--emulated CONFIG.toml`` lists the gadget that config describes through the emulated pyusb
backend instead of the system's libusb, so the command runs in CI without hardware. pyusb is
imported only when the command runs.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from device.usb.discovery import EdgeDevice

_CLASS_NAMES = {0x02: "CDC", 0x03: "HID", 0x0A: "CDC-data"}


def _usb_id(text: str) -> int:
    try:
        value = int(text, 16)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a hex USB id") from None
    if not 0 < value <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"{text!r} out of range 0x0001..0xffff")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``devices`` options to ``parser``."""
    parser.add_argument(
        "--emulated",
        metavar="CONFIG.toml",
        action="append",
        help="list the gadget of this device config via the emulated backend (repeatable)",
    )
    parser.add_argument("--vendor-id", type=_usb_id, help="hex vendor id (default 1d6b)")
    parser.add_argument("--product-id", type=_usb_id, help="hex product id (default 0104)")
    parser.add_argument("--json", action="store_true", help="one JSON object per device")


def run(args: argparse.Namespace) -> int:
    """Print the attached devices; 0 even when none are found."""
    try:
        from device.usb import discovery
    except ImportError as e:
        raise RuntimeError(f"pyusb is not installed ({e}); pip install pyusb") from None
    from device.usb.identity import DEFAULT_PRODUCT_ID, DEFAULT_VENDOR_ID

    backend, vendor_id, product_id = None, DEFAULT_VENDOR_ID, DEFAULT_PRODUCT_ID
    if args.emulated:
        from device.config import load_gadget_config
        from device.usb.emulated_backend import EmulatedBackend

        configs = [load_gadget_config(p) for p in args.emulated]
        backend = EmulatedBackend(*configs)
        vendor_id, product_id = configs[0].vendor_id, configs[0].product_id
    devices = discovery.list_edge_devices(
        backend,
        vendor_id=args.vendor_id or vendor_id,
        product_id=args.product_id or product_id,
    )
    for dev in devices:
        print(json.dumps(asdict(dev)) if args.json else format_device(dev))
    if not devices and not args.json:
        print("no pinfactory devices attached")
    return 0


def format_device(dev: EdgeDevice) -> str:
    """One device as a header line and one indented line per interface."""
    where = f"bus {dev.bus:03d} address {dev.address:03d}" if dev.bus is not None else "bus ?"
    lines = [
        f"{dev.vendor_id:04x}:{dev.product_id:04x} {where} serial={dev.serial or '?'} "
        f"firmware={dev.firmware_version} product={dev.product or '?'!s}"
    ]
    for i in dev.interfaces:
        cls = _CLASS_NAMES.get(i.cls, f"0x{i.cls:02x}")
        lines.append(
            f"  interface {i.number} alt {i.alternate}: {cls} "
            f"subclass={i.subclass} protocol={i.protocol} {i.name or ''}".rstrip()
        )
    return "\n".join(lines)
