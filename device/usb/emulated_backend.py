"""A pyusb backend that emulates the attached pinfactory gadget, for CI without hardware.

It presents what the composite gadget enumerates as: the device descriptor from a
:class:`~device.usb.identity.GadgetConfig`, one configuration with one HID interface per
HID function (class descriptor and report descriptor from :mod:`device.hid.descriptors`) and,
if configured, the two NCM interfaces (communication interface with CDC functional
descriptors, data interface with alt 0 empty and alt 1 carrying the bulk pair). Standard
GET_DESCRIPTOR requests, HID report descriptor requests and interrupt-IN reads of queued
reports work through ``usb.core``; anything else stalls like a real device would.
"""

from __future__ import annotations

import array
import errno
import struct
from collections import deque
from dataclasses import dataclass, field

import usb.backend
import usb.core

from device.hid.descriptors import HidFunction
from device.usb.identity import GadgetConfig, ncm_macs

DT_DEVICE, DT_CONFIG, DT_STRING, DT_INTERFACE, DT_ENDPOINT = 1, 2, 3, 4, 5
DT_HID, DT_HID_REPORT, CS_INTERFACE = 0x21, 0x22, 0x24
CLASS_HID, CLASS_CDC, CLASS_CDC_DATA = 0x03, 0x02, 0x0A
SUBCLASS_NCM = 0x0D
EP_BULK, EP_INTERRUPT = 0x02, 0x03
HID_INTERVAL = 4  # f_hid's default bInterval
LANGID_EN_US = 0x0409


@dataclass
class EndpointDesc:
    bEndpointAddress: int
    bmAttributes: int
    wMaxPacketSize: int
    bInterval: int
    bLength: int = 7
    bDescriptorType: int = DT_ENDPOINT
    bRefresh: int = 0
    bSynchAddress: int = 0
    extra_descriptors: list[int] = field(default_factory=list)

    def pack(self) -> bytes:
        return struct.pack(
            "<BBBBHB", 7, DT_ENDPOINT, self.bEndpointAddress, self.bmAttributes,
            self.wMaxPacketSize, self.bInterval,
        )  # fmt: skip


@dataclass
class InterfaceDesc:
    bInterfaceNumber: int
    bAlternateSetting: int
    bInterfaceClass: int
    bInterfaceSubClass: int
    bInterfaceProtocol: int
    iInterface: int
    endpoints: list[EndpointDesc]
    extra: bytes = b""
    hid: HidFunction | None = None
    bLength: int = 9
    bDescriptorType: int = DT_INTERFACE

    @property
    def bNumEndpoints(self) -> int:
        return len(self.endpoints)

    @property
    def extra_descriptors(self) -> list[int]:
        return list(self.extra)

    def pack(self) -> bytes:
        head = struct.pack(
            "<BBBBBBBBB", 9, DT_INTERFACE, self.bInterfaceNumber, self.bAlternateSetting,
            self.bNumEndpoints, self.bInterfaceClass, self.bInterfaceSubClass,
            self.bInterfaceProtocol, self.iInterface,
        )  # fmt: skip
        return head + self.extra + b"".join(e.pack() for e in self.endpoints)


@dataclass
class ConfigDesc:
    interfaces: list[list[InterfaceDesc]]  # [interface][alternate setting]
    iConfiguration: int
    bMaxPower: int  # in 2 mA units (USB 2.0)
    bConfigurationValue: int = 1
    bmAttributes: int = 0x80  # bus powered
    bLength: int = 9
    bDescriptorType: int = DT_CONFIG
    extra_descriptors: list[int] = field(default_factory=list)

    @property
    def bNumInterfaces(self) -> int:
        return len(self.interfaces)

    @property
    def wTotalLength(self) -> int:
        return len(self.pack())

    def pack(self) -> bytes:
        body = b"".join(alt.pack() for alts in self.interfaces for alt in alts)
        head = struct.pack(
            "<BBHBBBBB", 9, DT_CONFIG, 9 + len(body), self.bNumInterfaces,
            self.bConfigurationValue, self.iConfiguration, self.bmAttributes, self.bMaxPower,
        )  # fmt: skip
        return head + body


@dataclass
class DeviceDesc:
    idVendor: int
    idProduct: int
    bcdDevice: int
    bcdUSB: int
    bus: int
    address: int
    iManufacturer: int = 1
    iProduct: int = 2
    iSerialNumber: int = 3
    bNumConfigurations: int = 1
    bDeviceClass: int = 0  # per interface, as configfs leaves it by default
    bDeviceSubClass: int = 0
    bDeviceProtocol: int = 0
    bMaxPacketSize0: int = 64
    bLength: int = 18
    bDescriptorType: int = DT_DEVICE
    port_number: int | None = None
    port_numbers: tuple[int, ...] | None = None
    speed: int | None = 3  # high speed, pyusb's SPEED_HIGH

    def pack(self) -> bytes:
        return struct.pack(
            "<BBHBBBBHHHBBBB", 18, DT_DEVICE, self.bcdUSB, self.bDeviceClass,
            self.bDeviceSubClass, self.bDeviceProtocol, self.bMaxPacketSize0, self.idVendor,
            self.idProduct, self.bcdDevice, self.iManufacturer, self.iProduct,
            self.iSerialNumber, self.bNumConfigurations,
        )  # fmt: skip


def hid_class_descriptor(f: HidFunction) -> bytes:
    """HID descriptor (HID 1.11, 6.2.1): bcdHID 1.11, no country, one report descriptor."""
    return struct.pack("<BBHBBBH", 9, DT_HID, 0x0111, 0, 1, DT_HID_REPORT, len(f.report_desc))


class EmulatedGadget:
    """Descriptors and strings of one emulated gadget, plus its queued IN reports."""

    def __init__(self, config: GadgetConfig, bus: int = 1, address: int = 1):
        self.config = config
        self.strings: list[str] = [
            config.manufacturer,
            config.product,
            config.serial,
            config.configuration,
        ]
        self.device = DeviceDesc(
            idVendor=config.vendor_id, idProduct=config.product_id,
            bcdDevice=config.bcd_device, bcdUSB=config.bcd_usb, bus=bus, address=address,
        )  # fmt: skip
        self.configuration = ConfigDesc(
            self._interfaces(), iConfiguration=4, bMaxPower=config.max_power_ma // 2
        )
        self.in_reports: dict[int, deque[bytes]] = {}
        self.active_configuration = 0

    def _string(self, s: str) -> int:
        self.strings.append(s)
        return len(self.strings)

    def _interfaces(self) -> list[list[InterfaceDesc]]:
        out: list[list[InterfaceDesc]] = []
        ep_in, ep_out = 0x81, 0x01
        for _, f in self.config.hid_functions:
            eps = [EndpointDesc(ep_in, EP_INTERRUPT, f.report_length, HID_INTERVAL)]
            ep_in += 1
            if f.output_report_length:
                eps.append(EndpointDesc(ep_out, EP_INTERRUPT, f.report_length, HID_INTERVAL))
                ep_out += 1
            out.append([InterfaceDesc(
                len(out), 0, CLASS_HID, f.subclass, f.protocol, self._string(f.name), eps,
                extra=hid_class_descriptor(f), hid=f,
            )])  # fmt: skip
        if self.config.has_ncm:
            comm, data = len(out), len(out) + 1
            host_mac = ncm_macs(self.config.serial)[0].replace(":", "").upper()
            functional = b"".join([
                struct.pack("<BBBH", 5, CS_INTERFACE, 0x00, 0x0110),  # header, CDC 1.10
                struct.pack("<BBBBB", 5, CS_INTERFACE, 0x06, comm, data),  # union
                struct.pack(
                    "<BBBBIHHB", 13, CS_INTERFACE, 0x0F, self._string(host_mac), 0, 1514, 0, 0
                ),  # ethernet networking: iMACAddress, stats, max segment, filters, power
                struct.pack("<BBBHB", 6, CS_INTERFACE, 0x1A, 0x0100, 0),  # NCM 1.0
            ])  # fmt: skip
            notify = EndpointDesc(ep_in, EP_INTERRUPT, 16, 9)
            bulk = [EndpointDesc(ep_in + 1, EP_BULK, 512, 0), EndpointDesc(ep_out, EP_BULK, 512, 0)]
            name = self._string("CDC Network Control Model (NCM)")
            out.append([InterfaceDesc(comm, 0, CLASS_CDC, SUBCLASS_NCM, 0, name, [notify],
                                      extra=functional)])  # fmt: skip
            out.append([
                InterfaceDesc(data, 0, CLASS_CDC_DATA, 0, 1, 0, []),
                InterfaceDesc(data, 1, CLASS_CDC_DATA, 0, 1, self._string("CDC Network Data"),
                              bulk),
            ])  # fmt: skip
        return out

    def hid_interface(self, name: str) -> InterfaceDesc:
        """The interface of the HID function called ``name``."""
        for alts in self.configuration.interfaces:
            if alts[0].hid is not None and alts[0].hid.name == name:
                return alts[0]
        raise KeyError(f"no HID function {name!r} on this gadget")

    def push_report(self, name: str, data: bytes) -> None:
        """Queue an input report of HID function ``name`` for the host to read."""
        intf = self.hid_interface(name)
        assert intf.hid is not None
        if len(data) != intf.hid.report_length:
            raise ValueError(
                f"{name} report is {len(data)} bytes, expected {intf.hid.report_length}"
            )
        self.in_reports.setdefault(intf.endpoints[0].bEndpointAddress, deque()).append(data)

    def get_descriptor(self, recipient: int, dtype: int, index: int, w_index: int) -> bytes:
        if recipient == 0 and dtype == DT_DEVICE:
            return self.device.pack()
        if recipient == 0 and dtype == DT_CONFIG and index == 0:
            return self.configuration.pack()
        if recipient == 0 and dtype == DT_STRING:
            if index == 0:
                return struct.pack("<BBH", 4, DT_STRING, LANGID_EN_US)
            if 1 <= index <= len(self.strings) and w_index == LANGID_EN_US:
                text = self.strings[index - 1].encode("utf-16-le")
                return bytes([2 + len(text), DT_STRING]) + text
        if recipient == 1 and w_index < len(self.configuration.interfaces):
            f = self.configuration.interfaces[w_index][0].hid
            if f is not None and dtype == DT_HID_REPORT:
                return f.report_desc
            if f is not None and dtype == DT_HID:
                return hid_class_descriptor(f)
        raise _stall()


def _stall() -> usb.core.USBError:
    return usb.core.USBError("Pipe error", errno.EPIPE)


class EmulatedBackend(usb.backend.IBackend):
    """``usb.core.find(backend=EmulatedBackend(config))`` finds the emulated gadget(s)."""

    def __init__(self, *configs: GadgetConfig):
        super().__init__()
        self.gadgets = [EmulatedGadget(c, address=i + 1) for i, c in enumerate(configs)]

    def enumerate_devices(self):
        return iter(self.gadgets)

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return dev.device

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(f"configuration index {config} out of range")
        return dev.configuration

    def get_interface_descriptor(self, dev, intf, alt, config):
        return self.get_configuration_descriptor(dev, config).interfaces[intf][alt]

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return self.get_interface_descriptor(dev, intf, alt, config).endpoints[ep]

    def open_device(self, dev):
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        if config_value not in (0, dev_handle.configuration.bConfigurationValue):
            raise _stall()
        dev_handle.active_configuration = config_value

    def get_configuration(self, dev_handle):
        return dev_handle.active_configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        alts = dev_handle.configuration.interfaces
        if intf >= len(alts) or altsetting >= len(alts[intf]):
            raise _stall()

    def claim_interface(self, dev_handle, intf):
        if intf >= len(dev_handle.configuration.interfaces):
            raise usb.core.USBError("Entity not found", errno.ENOENT)

    def release_interface(self, dev_handle, intf):
        pass

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        queue = dev_handle.in_reports.get(ep)
        if not queue:
            raise usb.core.USBTimeoutError("Operation timed out", errno.ETIMEDOUT)
        data = queue.popleft()
        n = min(len(data), len(buff))
        buff[:n] = array.array("B", data[:n])
        return n

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        direction_in = bmRequestType & 0x80
        kind, recipient = (bmRequestType >> 5) & 3, bmRequestType & 0x1F
        if not (direction_in and kind == 0):
            raise _stall()
        if bRequest == 0x08:  # GET_CONFIGURATION
            payload = bytes([dev_handle.active_configuration])
        elif bRequest == 0x06:  # GET_DESCRIPTOR
            payload = dev_handle.get_descriptor(recipient, wValue >> 8, wValue & 0xFF, wIndex)
        else:
            raise _stall()
        n = min(len(payload), len(data))
        data[:n] = array.array("B", payload[:n])
        return n
