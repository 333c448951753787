"""pyusb's real core against the emulated gadget backend."""

import errno

import pytest
import usb.core
import usb.util
from hidtools.hid import ReportDescriptor

from device.hid.descriptors import HID_FUNCTIONS, KEYBOARD
from device.hid.reports import KeyboardReport
from device.usb.discovery import list_edge_devices
from device.usb.emulated_backend import EmulatedBackend
from device.usb.identity import GadgetConfig, ncm_macs

CONFIG = GadgetConfig(serial="PF-0042", bcd_device=0x0102)


@pytest.fixture
def backend():
    return EmulatedBackend(CONFIG)


def test_find_by_ids_and_strings(backend):
    dev = usb.core.find(idVendor=CONFIG.vendor_id, idProduct=CONFIG.product_id, backend=backend)
    assert dev is not None
    assert dev.bcdDevice == 0x0102
    assert (dev.manufacturer, dev.product, dev.serial_number) == (
        "pinfactory",
        "pinfactory edge device",
        "PF-0042",
    )
    assert usb.core.find(idVendor=0x1234, backend=backend) is None


def test_config_descriptor_bytes_agree_with_objects(backend):
    dev = usb.core.find(backend=backend)
    raw = bytes(usb.control.get_descriptor(dev, 1024, usb.util.DESC_TYPE_CONFIG, 0))
    cfg = dev.configurations()[0]
    assert len(raw) == cfg.wTotalLength and raw[4] == cfg.bNumInterfaces == 5
    assert cfg.bMaxPower == CONFIG.max_power_ma // 2
    # Walk the raw descriptors: the interface descriptors match pyusb's objects.
    intfs, i = [], 0
    while i < len(raw):
        if raw[i + 1] == usb.util.DESC_TYPE_INTERFACE:
            intfs.append(tuple(raw[i + 2 : i + 8]))
        i += raw[i]
    assert intfs == [
        (
            x.bInterfaceNumber,
            x.bAlternateSetting,
            x.bNumEndpoints,
            x.bInterfaceClass,
            x.bInterfaceSubClass,
            x.bInterfaceProtocol,
        )
        for x in cfg
    ]


@pytest.mark.parametrize("index,f", list(enumerate(HID_FUNCTIONS)), ids=lambda v: str(v))
def test_hid_interfaces_carry_the_one_descriptor(backend, index, f):
    dev = usb.core.find(backend=backend)
    intf = dev.configurations()[0][(index, 0)]
    assert (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (
        3,
        f.subclass,
        f.protocol,
    )
    ep_in = intf[0]
    assert ep_in.bEndpointAddress & 0x80 and ep_in.wMaxPacketSize == f.report_length
    hid_desc = bytes(intf.extra_descriptors)
    assert hid_desc[1] == 0x21 and int.from_bytes(hid_desc[7:9], "little") == len(f.report_desc)
    rdesc = bytes(dev.ctrl_transfer(0x81, 0x06, 0x2200, index, 4096))
    assert rdesc == f.report_desc
    assert ReportDescriptor.from_bytes(list(rdesc)).input_reports[-1].size == f.report_length


def test_ncm_interfaces_and_mac_string(backend):
    dev = usb.core.find(backend=backend)
    cfg = dev.configurations()[0]
    comm, data0, data1 = cfg[(3, 0)], cfg[(4, 0)], cfg[(4, 1)]
    assert (comm.bInterfaceClass, comm.bInterfaceSubClass) == (0x02, 0x0D)
    assert data0.bNumEndpoints == 0 and data1.bNumEndpoints == 2
    extra = bytes(comm.extra_descriptors)
    eth = extra.index(bytes([13, 0x24, 0x0F]))
    mac = usb.util.get_string(dev, extra[eth + 3])
    assert mac == ncm_macs("PF-0042")[0].replace(":", "").upper()


def test_interrupt_in_reads_queued_reports(backend):
    dev = usb.core.find(backend=backend)
    report = KeyboardReport(keys=(4,)).to_bytes()
    backend.gadgets[0].push_report(KEYBOARD.name, report)
    dev.set_configuration()
    assert dev.get_active_configuration().bConfigurationValue == 1
    assert bytes(dev.read(0x81, 8)) == report
    with pytest.raises(usb.core.USBTimeoutError):
        dev.read(0x81, 8, timeout=1)


def test_unsupported_request_stalls_with_epipe(backend):
    dev = usb.core.find(backend=backend)
    with pytest.raises(usb.core.USBError) as e:
        dev.ctrl_transfer(0x40, 0x01, 0, 0, b"x")  # vendor OUT
    assert (e.value.errno, e.value.backend_error_code, e.value.strerror) == (
        errno.EPIPE, -9, "Pipe error"
    )
    with pytest.raises(usb.core.USBError) as e:
        dev.ctrl_transfer(0x81, 0x06, 0x2200, 4, 64)  # report descriptor of a CDC interface
    assert e.value.errno == errno.EPIPE


def test_list_edge_devices(backend):
    second = GadgetConfig(serial="PF-0043", functions=("keyboard",))
    devices = list_edge_devices(backend=EmulatedBackend(CONFIG, second))
    assert [d.serial for d in devices] == ["PF-0042", "PF-0043"]
    d0, d1 = devices
    assert d0.firmware_version == "1.02" and d1.firmware_version == "1.00"
    assert (d0.vendor_id, d0.product_id) == (0x1D6B, 0x0104)
    assert [(i.number, i.alternate, i.cls, i.name) for i in d0.interfaces[:3]] == [
        (0, 0, 3, "keyboard"),
        (1, 0, 3, "abs-mouse"),
        (2, 0, 3, "rel-mouse"),
    ]
    assert [i.cls for i in d0.interfaces[3:]] == [0x02, 0x0A, 0x0A]
    assert [i.name for i in d1.interfaces] == ["keyboard"]
    assert list_edge_devices(backend=backend, vendor_id=0x1234) == []
