"""Descriptors parsed by hid-tools; every report builder checked against the parsed layout."""

import pytest
from hidtools.hid import ReportDescriptor

from device.hid.descriptors import (
    ABS_AXIS_MAX,
    ABS_MOUSE,
    HID_FUNCTIONS,
    KEYBOARD,
    REL_MOUSE,
    hid_function,
)
from device.hid.reports import AbsMouseReport, KeyboardLeds, KeyboardReport, RelMouseReport

# HID 1.11 Appendix B.1, byte for byte.
BOOT_KEYBOARD_SPEC = bytes.fromhex(
    "05010906a101050719e029e7150025017501950881029501750881019505750105081901"
    "2905910295017503910195067508150025650507190029658100c0"
)


def parsed(f):
    return ReportDescriptor.from_bytes(list(f.report_desc))


def fields_by_usage(report, data):
    """{usage name: values} for the non-constant fields of a parsed input report."""
    out = {}
    for f in report:
        if not f.is_const:
            out.setdefault(f.usage_name, []).extend(f.get_values(list(data)))
    return out


@pytest.mark.parametrize("f", HID_FUNCTIONS, ids=lambda f: f.name)
def test_descriptor_parses_and_report_length_matches(f):
    rd = parsed(f)
    assert rd.bytes == list(f.report_desc)  # hid-tools re-encodes it identically
    assert list(rd.input_reports) == [-1]  # no report IDs: what boot protocol requires
    assert rd.input_reports[-1].size == f.report_length
    out = rd.output_reports.get(-1)
    assert (out.size if out else 0) == f.output_report_length


def test_keyboard_is_the_boot_keyboard_of_the_spec():
    assert KEYBOARD.report_desc == BOOT_KEYBOARD_SPEC
    assert (KEYBOARD.subclass, KEYBOARD.protocol) == (1, 1)
    assert (REL_MOUSE.subclass, REL_MOUSE.protocol) == (1, 2)
    assert (ABS_MOUSE.subclass, ABS_MOUSE.protocol) == (0, 0)


def test_keyboard_report_layout_matches_parser():
    report = KeyboardReport(modifiers=0b0000_0010, keys=(0x04, 0x52)).to_bytes()
    assert len(report) == 8
    rd = parsed(KEYBOARD).input_reports[-1]
    values = fields_by_usage(rd, report)
    assert values["LeftShift"] == [1] and values["LeftControl"] == [0]
    keys = next(f for f in rd if f.is_array and not f.is_const)
    assert (keys.start, keys.size, keys.count) == (16, 8, 6)
    assert keys.get_values(list(report)) == [0x04, 0x52, 0, 0, 0, 0]


def test_keyboard_led_output_report_matches_parser():
    rd = parsed(KEYBOARD).output_reports[-1]
    data = KeyboardLeds(caps_lock=True, kana=True).to_bytes()
    values = fields_by_usage(rd, data)
    assert values["Caps Lock"] == [1] and values["Kana"] == [1] and values["Num Lock"] == [0]
    assert KeyboardLeds.from_bytes(data) == KeyboardLeds(caps_lock=True, kana=True)


def test_abs_mouse_layout_and_range_match_parser():
    rd = parsed(ABS_MOUSE).input_reports[-1]
    x = next(f for f in rd if f.usage_name == "X")
    assert (x.logical_min, x.logical_max, x.size) == (0, ABS_AXIS_MAX, 16)
    data = AbsMouseReport(buttons=0b101, x=ABS_AXIS_MAX, y=12345).to_bytes()
    values = fields_by_usage(rd, data)
    assert values["X"] == [ABS_AXIS_MAX] and values["Y"] == [12345]
    assert values["B1"] == [1] and values["B2"] == [0] and values["B3"] == [1]


@pytest.mark.parametrize("dx,dy,wheel", [(-127, 127, -1), (5, -5, 0), (0, 0, 127)])
def test_rel_mouse_signed_fields_match_parser(dx, dy, wheel):
    rd = parsed(REL_MOUSE).input_reports[-1]
    assert {f.usage_name: (f.logical_min, f.logical_max) for f in rd if f.size == 8} == {
        "X": (-127, 127),
        "Y": (-127, 127),
        "Wheel": (-127, 127),
    }
    data = RelMouseReport(buttons=0b010, dx=dx, dy=dy, wheel=wheel).to_bytes()
    values = fields_by_usage(rd, data)
    assert (values["X"], values["Y"], values["Wheel"]) == ([dx], [dy], [wheel])
    assert values["B2"] == [1]


def test_unknown_function_name_lists_known():
    with pytest.raises(ValueError, match="abs-mouse, keyboard, rel-mouse"):
        hid_function("joystick")
