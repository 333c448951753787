"""The emulated gadget through pyusb's core: NCM's interface association, f_hid's class
requests and output reports, and libusb's errno on every error."""

import errno

import pytest
import usb.backend.libusb1 as libusb1
import usb.control
import usb.core
import usb.util

from device.hid.reports import KeyboardLeds
from device.usb import emulated_backend as emu
from device.usb.emulated_backend import EmulatedBackend
from device.usb.identity import GadgetConfig

CONFIG = GadgetConfig(serial="PF-0042")
IAD = 0x0B


def attach(*configs):
    backend = EmulatedBackend(*configs)
    return backend, list(usb.core.find(find_all=True, backend=backend))


def raw_configuration(dev) -> bytes:
    """The whole configuration descriptor, read by a GET_DESCRIPTOR through usb.core."""
    head = bytes(usb.control.get_descriptor(dev, 9, usb.util.DESC_TYPE_CONFIG, 0))
    total = int.from_bytes(head[2:4], "little")
    return bytes(usb.control.get_descriptor(dev, total, usb.util.DESC_TYPE_CONFIG, 0))


def descriptors(raw: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(raw):
        out.append(raw[i : i + raw[i]])
        i += raw[i]
    assert i == len(raw)
    return out


def test_ncm_association_precedes_its_two_interfaces():
    _, (dev,) = attach(CONFIG)
    raw = raw_configuration(dev)
    descs = descriptors(raw)
    iads = [i for i, d in enumerate(descs) if d[1] == IAD]
    assert len(iads) == 1
    iad = descs[iads[0]]
    length, dtype, first, count, cls, sub, proto, i_function = iad
    assert (length, dtype, count, cls, sub, proto) == (8, IAD, 2, 0x02, 0x0D, 0x00)
    assert usb.util.get_string(dev, i_function) == "CDC NCM"
    # Right after it: the NCM control interface, numbered bFirstInterface.
    ctrl = descs[iads[0] + 1]
    assert ctrl[1] == usb.util.DESC_TYPE_INTERFACE and ctrl[2] == first == 3
    assert (ctrl[5], ctrl[6], ctrl[7]) == (0x02, 0x0D, 0x00)
    # The association covers the control and the data interface, and nothing after.
    numbers = {d[2]: d[5] for d in descs if d[1] == usb.util.DESC_TYPE_INTERFACE}
    assert [numbers[n] for n in range(first, first + count)] == [0x02, 0x0A]
    assert max(numbers) == first + count - 1
    cfg = dev.configurations()[0]
    assert cfg.wTotalLength == len(raw) and cfg.bNumInterfaces == first + count


def rebuilt(cfg) -> bytes:
    """The configuration's bytes again from pyusb's objects: each descriptor and its extra."""
    out = bytes(raw_head(cfg)) + bytes(cfg.extra_descriptors)
    for intf in cfg:
        out += emu.interface(intf.bInterfaceNumber, intf.bAlternateSetting, intf.bNumEndpoints,
                             intf.bInterfaceClass, intf.bInterfaceSubClass,
                             intf.bInterfaceProtocol, intf.iInterface)  # fmt: skip
        out += bytes(intf.extra_descriptors)
        for ep in intf:
            out += emu.endpoint(ep.bEndpointAddress, ep.bmAttributes, ep.wMaxPacketSize,
                                ep.bInterval) + bytes(ep.extra_descriptors)  # fmt: skip
    return out


def raw_head(cfg) -> bytes:
    return bytes([9, 2, cfg.wTotalLength & 0xFF, cfg.wTotalLength >> 8, cfg.bNumInterfaces,
                  cfg.bConfigurationValue, cfg.iConfiguration, cfg.bmAttributes,
                  cfg.bMaxPower])  # fmt: skip


@pytest.mark.parametrize(
    "functions,holder",
    [
        (("keyboard", "abs-mouse", "rel-mouse", "ncm"), "endpoint"),  # after rel-mouse's IN
        (("keyboard", "ncm"), "endpoint"),  # after the keyboard's OUT endpoint
        (("ncm",), "configuration"),  # nothing before it
        (("keyboard",), None),
    ],
)
def test_objects_hold_every_byte_where_libusb_puts_it(functions, holder):
    _, (dev,) = attach(GadgetConfig(serial="PF-0042", functions=functions))
    raw = raw_configuration(dev)
    cfg = dev.configurations()[0]
    assert rebuilt(cfg) == raw
    iad = next((d for d in descriptors(raw) if d[1] == IAD), None)
    if holder is None:
        assert iad is None
        return
    if holder == "configuration":
        assert bytes(cfg.extra_descriptors) == iad
    else:
        last_hid = cfg[(len(functions) - 2, 0)]
        assert bytes(last_hid[last_hid.bNumEndpoints - 1].extra_descriptors) == iad
    ctrl = cfg[(iad[2], 0)]
    assert ctrl.bInterfaceClass == 0x02
    assert {d[1] for d in descriptors(bytes(ctrl.extra_descriptors))} == {0x24}  # CDC only


def test_set_report_reaches_a_function_without_out_endpoint():
    backend, (dev,) = attach(CONFIG)
    gadget = backend.gadgets[0]
    mouse = dev.configurations()[0][(gadget.hid("abs-mouse").interface, 0)]
    assert mouse.bNumEndpoints == 1  # no_out_endpoint=1: output reports come by SET_REPORT
    n = dev.ctrl_transfer(0x21, 0x09, 0x0200, mouse.bInterfaceNumber, b"\x05")
    assert n == 1 and gadget.read_output("abs-mouse") == b"\x05"
    assert gadget.read_output("abs-mouse") is None  # read once, as /dev/hidgN hands it out
    dev.ctrl_transfer(0x21, 0x09, 0x0200, mouse.bInterfaceNumber, b"\x01")
    dev.ctrl_transfer(0x21, 0x09, 0x0200, mouse.bInterfaceNumber, b"\x02")
    assert gadget.read_output("abs-mouse") == b"\x02"  # f_hid keeps only the latest
    assert gadget.read_output("abs-mouse") is None


def test_keyboard_leds_come_on_its_out_endpoint_and_set_report_stalls():
    backend, (dev,) = attach(CONFIG)
    gadget = backend.gadgets[0]
    kbd = dev.configurations()[0][(gadget.hid("keyboard").interface, 0)]
    out_ep = kbd[1].bEndpointAddress
    assert out_ep & 0x80 == 0 and kbd[1].bmAttributes == 0x03
    leds = KeyboardLeds(num_lock=True, caps_lock=True)
    dev.set_configuration()
    assert dev.write(out_ep, leds.to_bytes()) == 1
    assert KeyboardLeds.from_bytes(gadget.read_output("keyboard")) == leds
    with pytest.raises(usb.core.USBError) as e:  # f_hid with an OUT endpoint: stall
        dev.ctrl_transfer(0x21, 0x09, 0x0200, kbd.bInterfaceNumber, leds.to_bytes())
    assert e.value.errno == errno.EPIPE
    assert gadget.read_output("keyboard") is None


def test_idle_and_protocol_requests():
    _, (dev,) = attach(CONFIG)
    assert bytes(dev.ctrl_transfer(0xA1, 0x02, 0, 0, 1)) == b"\x01"  # f_hid's idle after bind
    dev.ctrl_transfer(0x21, 0x0A, 0x0000, 0)  # SET_IDLE 0, as usbhid sends to keyboards
    assert bytes(dev.ctrl_transfer(0xA1, 0x02, 0, 0, 1)) == b"\x00"
    dev.ctrl_transfer(0x21, 0x0B, 0, 0)  # boot protocol, keyboard is a boot device
    assert bytes(dev.ctrl_transfer(0xA1, 0x03, 0, 0, 1)) == b"\x00"
    with pytest.raises(usb.core.USBError) as e:
        dev.ctrl_transfer(0x21, 0x0B, 0, 1)  # abs-mouse has no boot protocol
    assert e.value.errno == errno.EPIPE


def test_errors_carry_libusbs_errno():
    backend, (dev,) = attach(CONFIG)
    dev.set_configuration()
    with pytest.raises(usb.core.USBTimeoutError) as e:
        dev.read(0x81, 8, timeout=1)  # nothing queued
    assert e.value.errno == errno.ETIMEDOUT and e.value.backend_error_code == -7
    with pytest.raises(usb.core.USBError) as e:
        backend.intr_write(backend.gadgets[0], 0x05, 0, b"\x00", 10)  # no such endpoint
    assert e.value.errno == errno.EIO
    backend.gadgets[0].unplug()
    with pytest.raises(usb.core.USBError) as e:
        dev.read(0x81, 8, timeout=1)
    assert e.value.errno == errno.ENODEV and e.value.backend_error_code == -4
    assert usb.core.find(backend=backend) is None


@pytest.mark.parametrize("code", sorted(emu._LIBUSB_ERRORS))
def test_error_table_is_pyusbs_libusb1_table(code):
    e = emu.usb_error(code)
    assert e.errno == libusb1._libusb_errno[code]
    assert e.strerror == libusb1._str_error_map[code]
    assert e.backend_error_code == code
    assert isinstance(e, usb.core.USBTimeoutError) == (code == libusb1.LIBUSB_ERROR_TIMEOUT)
