"""A pyusb backend that emulates the attached pinfactory gadget, for CI without hardware.

It presents what the composite gadget enumerates as. The configuration descriptor is built
as raw bytes in the order the kernel's functions send them: per HID function (f_hid.c) the
interface, HID class descriptor and interrupt endpoints; for NCM (f_ncm.c) the interface
association descriptor, the communication interface with its CDC functional descriptors and
notify endpoint, then the data interface with alt 0 empty and alt 1 carrying the bulk pair.
The descriptor objects pyusb's core reads are parsed from those bytes with libusb's rules for
where class descriptors go (``extra`` of the configuration, interface or endpoint they
follow), so the IAD lands where libusb puts it.

Requests are answered as f_hid's ``hidg_setup`` answers them: GET_DESCRIPTOR (device,
configuration, strings, HID and report descriptors), GET/SET_IDLE, GET/SET_PROTOCOL and
SET_REPORT, which a function without an interrupt OUT endpoint accepts (the data is what
``/dev/hidgN`` reads) and one with an OUT endpoint stalls, its output reports arriving on
that endpoint instead. Interrupt IN reads return queued reports. Errors are the
:class:`usb.core.USBError` libusb's backend raises: a stall is ``EPIPE``, a transfer on an
endpoint the configuration lacks ``EIO``, a detached device ``ENODEV``.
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
DT_INTERFACE_ASSOCIATION = 0x0B
DT_HID, DT_HID_REPORT, CS_INTERFACE = 0x21, 0x22, 0x24
CLASS_HID, CLASS_CDC, CLASS_CDC_DATA = 0x03, 0x02, 0x0A
SUBCLASS_NCM, PROTO_NONE, PROTO_NCM_NTB = 0x0D, 0x00, 0x01
NCM_CAPS = 0x11  # f_ncm NCAPS: SetEthernetPacketFilter and CRC mode
EP_BULK, EP_INTERRUPT = 0x02, 0x03
HID_INTERVAL = 4  # f_hid's default high-speed bInterval
LANGID_EN_US = 0x0409
# Standard and HID class requests (USB 2.0 9.4, HID 1.11 7.2).
GET_DESCRIPTOR, GET_CONFIGURATION = 0x06, 0x08
HID_GET_IDLE, HID_GET_PROTOCOL = 0x02, 0x03
HID_SET_REPORT, HID_SET_IDLE, HID_SET_PROTOCOL = 0x09, 0x0A, 0x0B
HID_REPORT_OUTPUT = 2
# libusb's error codes and what pyusb's libusb1 backend raises for them.
LIBUSB_ERROR_IO, LIBUSB_ERROR_NO_DEVICE, LIBUSB_ERROR_NOT_FOUND = -1, -4, -5
LIBUSB_ERROR_TIMEOUT, LIBUSB_ERROR_PIPE = -7, -9
_LIBUSB_ERRORS = {
    LIBUSB_ERROR_IO: ("Input/output error", errno.EIO),
    LIBUSB_ERROR_NO_DEVICE: ("No such device (it may have been disconnected)", errno.ENODEV),
    LIBUSB_ERROR_NOT_FOUND: ("Entity not found", errno.ENOENT),
    LIBUSB_ERROR_TIMEOUT: ("Operation timed out", errno.ETIMEDOUT),
    LIBUSB_ERROR_PIPE: ("Pipe error", errno.EPIPE),
}


def usb_error(code: int) -> usb.core.USBError:
    """The exception pyusb's libusb1 backend raises for libusb error ``code``."""
    text, err = _LIBUSB_ERRORS[code]
    cls = usb.core.USBTimeoutError if code == LIBUSB_ERROR_TIMEOUT else usb.core.USBError
    return cls(text, code, err)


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


@dataclass
class InterfaceDesc:
    bInterfaceNumber: int
    bAlternateSetting: int
    bNumEndpoints: int
    bInterfaceClass: int
    bInterfaceSubClass: int
    bInterfaceProtocol: int
    iInterface: int
    endpoints: list[EndpointDesc] = field(default_factory=list)
    extra_descriptors: list[int] = field(default_factory=list)
    bLength: int = 9
    bDescriptorType: int = DT_INTERFACE


@dataclass
class ConfigDesc:
    wTotalLength: int
    bNumInterfaces: int
    bConfigurationValue: int
    iConfiguration: int
    bmAttributes: int
    bMaxPower: int  # in 2 mA units (USB 2.0)
    interfaces: list[list[InterfaceDesc]] = field(default_factory=list)  # [intf][alt]
    extra_descriptors: list[int] = field(default_factory=list)
    bLength: int = 9
    bDescriptorType: int = DT_CONFIG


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


def interface(number: int, alt: int, n_eps: int, cls: int, sub: int, proto: int, i: int) -> bytes:
    """A standard interface descriptor (USB 2.0 9.6.5)."""
    return struct.pack("<9B", 9, DT_INTERFACE, number, alt, n_eps, cls, sub, proto, i)


def endpoint(address: int, attributes: int, max_packet: int, interval: int) -> bytes:
    """A standard endpoint descriptor (USB 2.0 9.6.6)."""
    return struct.pack("<BBBBHB", 7, DT_ENDPOINT, address, attributes, max_packet, interval)


def association(first: int, count: int, cls: int, sub: int, proto: int, i: int) -> bytes:
    """An interface association descriptor (USB 2.0 ECN, f_ncm's ``ncm_iad_desc``)."""
    return struct.pack("<8B", 8, DT_INTERFACE_ASSOCIATION, first, count, cls, sub, proto, i)


def hid_class_descriptor(f: HidFunction) -> bytes:
    """HID descriptor (HID 1.11, 6.2.1): bcdHID 1.11, no country, one report descriptor."""
    return struct.pack("<BBHBBBH", 9, DT_HID, 0x0111, 0, 1, DT_HID_REPORT, len(f.report_desc))


def split_descriptors(raw: bytes) -> list[bytes]:
    """The descriptors of a configuration, each as its own bytes (by bLength)."""
    out, i = [], 0
    while i < len(raw):
        n = raw[i]
        if n < 2 or i + n > len(raw):
            raise ValueError(f"descriptor at offset {i} has bLength={n}, {len(raw) - i} left")
        out.append(raw[i : i + n])
        i += n
    return out


def parse_configuration(raw: bytes) -> ConfigDesc:
    """Descriptor objects from a configuration's bytes, as libusb's parser builds them.

    Descriptors that are not interfaces or endpoints become the ``extra`` of the
    configuration, interface or endpoint they follow (libusb ``parse_configuration``).
    """
    descs = split_descriptors(raw)
    head = descs[0]
    if head[1] != DT_CONFIG:
        raise ValueError(f"configuration starts with descriptor type {head[1]:#04x}")
    total, n_intf, value, i_config, attrs, power = struct.unpack("<HBBBBB", head[2:9])
    cfg = ConfigDesc(total, n_intf, value, i_config, attrs, power)
    stops = (DT_INTERFACE, DT_ENDPOINT, DT_CONFIG, DT_DEVICE)
    pos = 1

    def extra() -> list[int]:
        nonlocal pos
        out: list[int] = []
        while pos < len(descs) and descs[pos][1] not in stops:
            out += descs[pos]
            pos += 1
        return out

    cfg.extra_descriptors = extra()
    while pos < len(descs):
        d = descs[pos]
        pos += 1
        alt = InterfaceDesc(*d[2:9])
        alt.extra_descriptors = extra()
        for _ in range(alt.bNumEndpoints):
            e = descs[pos]
            pos += 1
            address, attributes, max_packet, interval = struct.unpack("<BBHB", e[2:7])
            ep = EndpointDesc(address, attributes, max_packet, interval)
            ep.extra_descriptors = extra()
            alt.endpoints.append(ep)
        if cfg.interfaces and cfg.interfaces[-1][0].bInterfaceNumber == alt.bInterfaceNumber:
            cfg.interfaces[-1].append(alt)
        else:
            cfg.interfaces.append([alt])
    return cfg


@dataclass
class HidState:
    """One HID function as the gadget side sees it."""

    function: HidFunction
    interface: int
    in_ep: int
    out_ep: int | None
    idle: int = 1  # f_hid's defaults after bind
    protocol: int = 1  # report protocol
    # What /dev/hidgN reads: SET_REPORT keeps only the latest (f_hid's set_report_buf), the
    # OUT endpoint queues each report.
    output: deque[bytes] = field(default_factory=deque)


class EmulatedGadget:
    """Descriptors and strings of one emulated gadget, its queued IN and received OUT reports."""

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
        self.hids: list[HidState] = []
        self.raw_configuration = self._build()
        self.configuration = parse_configuration(self.raw_configuration)
        self.in_reports: dict[int, deque[bytes]] = {}
        self.active_configuration = 0
        self.attached = True

    def _string(self, s: str) -> int:
        self.strings.append(s)
        return len(self.strings)

    def _build(self) -> bytes:
        body, n_intf = b"", 0
        ep_in, ep_out = 0x81, 0x01
        for _, f in self.config.hid_functions:
            out_ep = ep_out if f.output_report_length else None
            self.hids.append(HidState(f, n_intf, ep_in, out_ep))
            body += interface(n_intf, 0, 1 + (out_ep is not None), CLASS_HID, f.subclass,
                              f.protocol, self._string(f.name))  # fmt: skip
            body += hid_class_descriptor(f) + endpoint(ep_in, EP_INTERRUPT, f.report_length,
                                                       HID_INTERVAL)  # fmt: skip
            if out_ep is not None:
                body += endpoint(out_ep, EP_INTERRUPT, f.report_length, HID_INTERVAL)
                ep_out += 1
            ep_in += 1
            n_intf += 1
        if self.config.has_ncm:
            comm, data = n_intf, n_intf + 1
            # f_ncm attaches its strings in this order: control, MAC, data, association.
            i_ctrl = self._string("CDC Network Control Model (NCM)")
            i_mac = self._string(ncm_macs(self.config.serial)[0].replace(":", "").upper())
            i_data = self._string("CDC Network Data")
            i_iad = self._string("CDC NCM")
            body += b"".join([
                association(comm, 2, CLASS_CDC, SUBCLASS_NCM, PROTO_NONE, i_iad),
                interface(comm, 0, 1, CLASS_CDC, SUBCLASS_NCM, PROTO_NONE, i_ctrl),
                struct.pack("<BBBH", 5, CS_INTERFACE, 0x00, 0x0110),  # header, CDC 1.10
                struct.pack("<BBBBB", 5, CS_INTERFACE, 0x06, comm, data),  # union
                # ethernet networking: iMACAddress, no statistics, max segment, no filters
                struct.pack("<BBBBIHHB", 13, CS_INTERFACE, 0x0F, i_mac, 0, 1514, 0, 0),
                struct.pack("<BBBHB", 6, CS_INTERFACE, 0x1A, 0x0100, NCM_CAPS),  # NCM 1.0
                endpoint(ep_in, EP_INTERRUPT, 16, 9),  # notify: 16 bytes, every 32 ms
                interface(data, 0, 0, CLASS_CDC_DATA, 0, PROTO_NCM_NTB, i_data),
                interface(data, 1, 2, CLASS_CDC_DATA, 0, PROTO_NCM_NTB, i_data),
                endpoint(ep_in + 1, EP_BULK, 512, 0),
                endpoint(ep_out, EP_BULK, 512, 0),
            ])  # fmt: skip
            n_intf += 2
        head = struct.pack(
            "<BBHBBBBB", 9, DT_CONFIG, 9 + len(body), n_intf, 1, 4, 0x80,
            self.config.max_power_ma // 2,
        )  # fmt: skip
        return head + body

    def hid(self, name: str) -> HidState:
        """The HID function called ``name``."""
        for h in self.hids:
            if h.function.name == name:
                return h
        raise KeyError(f"no HID function {name!r} on this gadget")

    def hid_interface(self, name: str) -> InterfaceDesc:
        """The interface descriptor of the HID function called ``name``."""
        return self.configuration.interfaces[self.hid(name).interface][0]

    def push_report(self, name: str, data: bytes) -> None:
        """Queue an input report of HID function ``name`` for the host to read."""
        h = self.hid(name)
        if len(data) != h.function.report_length:
            raise ValueError(
                f"{name} report is {len(data)} bytes, expected {h.function.report_length}"
            )
        self.in_reports.setdefault(h.in_ep, deque()).append(data)

    def read_output(self, name: str) -> bytes | None:
        """The next output report the host sent function ``name`` (what /dev/hidgN reads)."""
        out = self.hid(name).output
        return out.popleft() if out else None

    def unplug(self) -> None:
        """Detach the device: it leaves enumeration and open handles fail with ENODEV."""
        self.attached = False

    def get_descriptor(self, recipient: int, dtype: int, index: int, w_index: int) -> bytes:
        if recipient == 0 and dtype == DT_DEVICE:
            return self.device.pack()
        if recipient == 0 and dtype == DT_CONFIG and index == 0:
            return self.raw_configuration
        if recipient == 0 and dtype == DT_STRING:
            if index == 0:
                return struct.pack("<BBH", 4, DT_STRING, LANGID_EN_US)
            if 1 <= index <= len(self.strings) and w_index == LANGID_EN_US:
                text = self.strings[index - 1].encode("utf-16-le")
                return bytes([2 + len(text), DT_STRING]) + text
        h = self._hid_at(w_index) if recipient == 1 else None
        if h is not None and dtype == DT_HID_REPORT:
            return h.function.report_desc
        if h is not None and dtype == DT_HID:
            return hid_class_descriptor(h.function)
        raise usb_error(LIBUSB_ERROR_PIPE)

    def _hid_at(self, number: int) -> HidState | None:
        return next((h for h in self.hids if h.interface == number), None)

    def hid_request(self, request_type: int, request: int, value: int, index: int,
                    data: bytes, length: int) -> bytes:  # fmt: skip
        """A HID class request to interface ``index``, answered as f_hid's hidg_setup."""
        h = self._hid_at(index & 0xFF)
        if h is None:
            raise usb_error(LIBUSB_ERROR_PIPE)
        if request_type == 0xA1 and request == HID_GET_IDLE:
            return bytes([h.idle])[:length]
        if request_type == 0xA1 and request == HID_GET_PROTOCOL:
            return bytes([h.protocol])[:length]
        if request_type == 0x21 and request == HID_SET_IDLE:
            h.idle = value >> 8
            return b""
        if request_type == 0x21 and request == HID_SET_PROTOCOL:
            if value > 1 or not h.function.is_boot:
                raise usb_error(LIBUSB_ERROR_PIPE)
            h.protocol = value
            return b""
        if request_type == 0x21 and request == HID_SET_REPORT:
            if h.out_ep is not None:
                raise usb_error(LIBUSB_ERROR_PIPE)  # f_hid: use_out_ep -> stall
            if data:
                h.output.clear()  # one set_report_buf, replaced by the next SET_REPORT
                h.output.append(bytes(data))
            return b""
        raise usb_error(LIBUSB_ERROR_PIPE)

    def receive_out(self, ep: int, data: bytes) -> int:
        """An interrupt OUT transfer from the host to endpoint ``ep``."""
        h = next((h for h in self.hids if h.out_ep == ep), None)
        if h is None:
            raise usb_error(LIBUSB_ERROR_IO)  # usbfs refuses an endpoint the config lacks
        h.output.append(bytes(data))
        return len(data)


class EmulatedBackend(usb.backend.IBackend):
    """``usb.core.find(backend=EmulatedBackend(config))`` finds the emulated gadget(s)."""

    def __init__(self, *configs: GadgetConfig):
        super().__init__()
        self.gadgets = [EmulatedGadget(c, address=i + 1) for i, c in enumerate(configs)]

    def enumerate_devices(self):
        return iter([g for g in self.gadgets if g.attached])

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
        _attached(dev)
        return dev

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        _attached(dev_handle)
        if config_value not in (0, dev_handle.configuration.bConfigurationValue):
            raise usb_error(LIBUSB_ERROR_PIPE)
        dev_handle.active_configuration = config_value

    def get_configuration(self, dev_handle):
        _attached(dev_handle)
        return dev_handle.active_configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        _attached(dev_handle)
        alts = dev_handle.configuration.interfaces
        if intf >= len(alts) or altsetting >= len(alts[intf]):
            raise usb_error(LIBUSB_ERROR_PIPE)

    def claim_interface(self, dev_handle, intf):
        _attached(dev_handle)
        if intf >= len(dev_handle.configuration.interfaces):
            raise usb_error(LIBUSB_ERROR_NOT_FOUND)

    def release_interface(self, dev_handle, intf):
        pass

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        _attached(dev_handle)
        if not any(h.in_ep == ep for h in dev_handle.hids):
            raise usb_error(LIBUSB_ERROR_IO)
        queue = dev_handle.in_reports.get(ep)
        if not queue:
            raise usb_error(LIBUSB_ERROR_TIMEOUT)
        data = queue.popleft()
        n = min(len(data), len(buff))
        buff[:n] = array.array("B", data[:n])
        return n

    def intr_write(self, dev_handle, ep, intf, data, timeout):
        _attached(dev_handle)
        return dev_handle.receive_out(ep, bytes(data))

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        _attached(dev_handle)
        direction_in = bmRequestType & 0x80
        kind, recipient = (bmRequestType >> 5) & 3, bmRequestType & 0x1F
        if kind == 1 and recipient == 1:  # class request to an interface
            payload = dev_handle.hid_request(
                bmRequestType, bRequest, wValue, wIndex,
                b"" if direction_in else bytes(data), len(data) if direction_in else 0,
            )  # fmt: skip
            if not direction_in:
                return len(data)
        elif direction_in and kind == 0 and bRequest == GET_CONFIGURATION:
            payload = bytes([dev_handle.active_configuration])
        elif direction_in and kind == 0 and bRequest == GET_DESCRIPTOR:
            payload = dev_handle.get_descriptor(recipient, wValue >> 8, wValue & 0xFF, wIndex)
        else:
            raise usb_error(LIBUSB_ERROR_PIPE)
        n = min(len(payload), len(data))
        data[:n] = array.array("B", payload[:n])
        return n


def _attached(dev: EmulatedGadget) -> None:
    if not dev.attached:
        raise usb_error(LIBUSB_ERROR_NO_DEVICE)
