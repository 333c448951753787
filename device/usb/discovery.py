"""Host-side discovery of attached pinfactory edge devices through pyusb."""

from __future__ import annotations

from dataclasses import dataclass

import usb.core
import usb.util

from device.usb.identity import DEFAULT_PRODUCT_ID, DEFAULT_VENDOR_ID, bcd_version


@dataclass(frozen=True)
class InterfaceInfo:
    number: int
    alternate: int
    cls: int
    subclass: int
    protocol: int
    name: str | None


@dataclass(frozen=True)
class EdgeDevice:
    """What ``pinfactory devices`` shows for one attached device."""

    vendor_id: int
    product_id: int
    serial: str | None
    manufacturer: str | None
    product: str | None
    firmware_version: str
    bus: int | None
    address: int | None
    interfaces: tuple[InterfaceInfo, ...]


def list_edge_devices(
    backend: object | None = None,
    vendor_id: int = DEFAULT_VENDOR_ID,
    product_id: int = DEFAULT_PRODUCT_ID,
) -> list[EdgeDevice]:
    """Attached devices with the given ids; ``backend=None`` uses pyusb's system backend.

    Raises RuntimeError with one clear line when no libusb backend is installed.
    """
    try:
        found = usb.core.find(
            find_all=True, backend=backend, idVendor=vendor_id, idProduct=product_id
        )
        devices = list(found)
    except usb.core.NoBackendError:
        raise RuntimeError("no USB backend: install libusb-1.0 to list devices") from None
    return [_describe(d) for d in devices]


def _string(dev: usb.core.Device, index: int) -> str | None:
    try:
        return usb.util.get_string(dev, index)
    except (usb.core.USBError, ValueError):
        return None  # permissions or a device that stalls string requests


def _describe(dev: usb.core.Device) -> EdgeDevice:
    cfg = dev.configurations()[0]
    interfaces = tuple(
        InterfaceInfo(
            number=i.bInterfaceNumber,
            alternate=i.bAlternateSetting,
            cls=i.bInterfaceClass,
            subclass=i.bInterfaceSubClass,
            protocol=i.bInterfaceProtocol,
            name=_string(dev, i.iInterface),
        )
        for i in cfg
    )
    return EdgeDevice(
        vendor_id=dev.idVendor,
        product_id=dev.idProduct,
        serial=_string(dev, dev.iSerialNumber),
        manufacturer=_string(dev, dev.iManufacturer),
        product=_string(dev, dev.iProduct),
        firmware_version=bcd_version(dev.bcdDevice),
        bus=dev.bus,
        address=dev.address,
        interfaces=interfaces,
    )
