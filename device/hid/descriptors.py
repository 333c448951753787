"""HID report descriptors for the three gadget functions, defined once.

Every user of a descriptor (the configfs setup in ``firmware``, the emulated host, the pyusb
emulated backend, the report builders) reads the :class:`HidFunction` objects below. The
descriptor bytes are assembled from HID short items (HID 1.11, section 6.2.2) so each line
reads like the specification's tables.
"""

from __future__ import annotations

from dataclasses import dataclass

# Logical range of the absolute pointer axes; 15 bits so the value stays positive in a
# signed 16-bit field, which is what Windows' absolute-pointer handling expects.
ABS_AXIS_MAX = 32767
# Relative axes are int8 with the symmetric range the boot mouse uses.
REL_AXIS_MIN = -127
REL_AXIS_MAX = 127
# Keyboard array items cover usages 0x00..0x65 (the boot keyboard's "Keyboard Application").
KEYCODE_MAX = 0x65
KEYBOARD_ROLLOVER = 6
MOUSE_BUTTONS = 3


def _item(prefix: int, value: int, *, signed: bool) -> bytes:
    """One short item: the smallest of 1, 2 or 4 data bytes that holds ``value``."""
    for size, code in ((1, 1), (2, 2), (4, 3)):
        bits = 8 * size
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        if lo <= value <= hi:
            return bytes([prefix | code]) + value.to_bytes(size, "little", signed=signed)
    raise ValueError(f"item value {value} does not fit in 4 bytes")


def usage_page(page: int) -> bytes:
    return _item(0x04, page, signed=False)


def usage(u: int) -> bytes:
    return _item(0x08, u, signed=False)


def usage_min(u: int) -> bytes:
    return _item(0x18, u, signed=False)


def usage_max(u: int) -> bytes:
    return _item(0x28, u, signed=False)


def logical_min(v: int) -> bytes:
    return _item(0x14, v, signed=True)


def logical_max(v: int) -> bytes:
    return _item(0x24, v, signed=True)


def report_size(bits: int) -> bytes:
    return _item(0x74, bits, signed=False)


def report_count(n: int) -> bytes:
    return _item(0x94, n, signed=False)


def collection(kind: int) -> bytes:
    return _item(0xA0, kind, signed=False)


END_COLLECTION = b"\xc0"
APPLICATION, PHYSICAL = 0x01, 0x00
# Main item flags (HID 1.11, 6.2.2.5): bit0 Constant, bit1 Variable, bit2 Relative.
DATA_ARRAY_ABS, DATA_VAR_ABS, CONST, DATA_VAR_REL = 0x00, 0x02, 0x01, 0x06


def input_item(flags: int) -> bytes:
    return _item(0x80, flags, signed=False)


def output_item(flags: int) -> bytes:
    return _item(0x90, flags, signed=False)


PAGE_GENERIC_DESKTOP, PAGE_KEYBOARD, PAGE_LED, PAGE_BUTTON = 0x01, 0x07, 0x08, 0x09
USAGE_POINTER, USAGE_MOUSE, USAGE_KEYBOARD = 0x01, 0x02, 0x06
USAGE_X, USAGE_Y, USAGE_WHEEL = 0x30, 0x31, 0x38


@dataclass(frozen=True)
class HidFunction:
    """One HID gadget function: what configfs, the emulated host and pyusb all read.

    ``protocol`` and ``subclass`` are the interface's bInterfaceProtocol/bInterfaceSubClass
    (1/1 boot keyboard, 2/1 boot mouse, 0/0 no boot protocol). ``report_length`` is the
    input report size in bytes (the f_hid ``report_length`` attribute).
    ``output_report_length`` is the host-to-device report size (0 if none).
    """

    name: str
    report_desc: bytes
    report_length: int
    protocol: int
    subclass: int
    output_report_length: int = 0

    @property
    def is_boot(self) -> bool:
        """True if the function speaks a boot protocol (BIOS-compatible)."""
        return self.subclass == 1


def _mouse_buttons() -> bytes:
    return b"".join(
        [
            usage_page(PAGE_BUTTON),
            usage_min(1),
            usage_max(MOUSE_BUTTONS),
            logical_min(0),
            logical_max(1),
            report_count(MOUSE_BUTTONS),
            report_size(1),
            input_item(DATA_VAR_ABS),
            report_count(1),
            report_size(8 - MOUSE_BUTTONS),
            input_item(CONST),
        ]
    )


def _mouse(axes: bytes) -> bytes:
    return b"".join(
        [
            usage_page(PAGE_GENERIC_DESKTOP),
            usage(USAGE_MOUSE),
            collection(APPLICATION),
            usage(USAGE_POINTER),
            collection(PHYSICAL),
            _mouse_buttons(),
            axes,
            END_COLLECTION,
            END_COLLECTION,
        ]
    )


# HID 1.11 Appendix B.1: modifiers byte, reserved byte, 6 keycodes; LED output byte.
_KEYBOARD_DESC = b"".join(
    [
        usage_page(PAGE_GENERIC_DESKTOP),
        usage(USAGE_KEYBOARD),
        collection(APPLICATION),
        usage_page(PAGE_KEYBOARD),
        usage_min(0xE0),
        usage_max(0xE7),
        logical_min(0),
        logical_max(1),
        report_size(1),
        report_count(8),
        input_item(DATA_VAR_ABS),
        report_count(1),
        report_size(8),
        input_item(CONST),
        report_count(5),
        report_size(1),
        usage_page(PAGE_LED),
        usage_min(1),
        usage_max(5),
        output_item(DATA_VAR_ABS),
        report_count(1),
        report_size(3),
        output_item(CONST),
        report_count(KEYBOARD_ROLLOVER),
        report_size(8),
        logical_min(0),
        logical_max(KEYCODE_MAX),
        usage_page(PAGE_KEYBOARD),
        usage_min(0),
        usage_max(KEYCODE_MAX),
        input_item(DATA_ARRAY_ABS),
        END_COLLECTION,
    ]
)

_ABS_AXES = b"".join(
    [
        usage_page(PAGE_GENERIC_DESKTOP),
        usage(USAGE_X),
        usage(USAGE_Y),
        logical_min(0),
        logical_max(ABS_AXIS_MAX),
        report_size(16),
        report_count(2),
        input_item(DATA_VAR_ABS),
    ]
)

_REL_AXES = b"".join(
    [
        usage_page(PAGE_GENERIC_DESKTOP),
        usage(USAGE_X),
        usage(USAGE_Y),
        usage(USAGE_WHEEL),
        logical_min(REL_AXIS_MIN),
        logical_max(REL_AXIS_MAX),
        report_size(8),
        report_count(3),
        input_item(DATA_VAR_REL),
    ]
)

KEYBOARD = HidFunction(
    name="keyboard",
    report_desc=_KEYBOARD_DESC,
    report_length=8,
    protocol=1,
    subclass=1,
    output_report_length=1,
)
ABS_MOUSE = HidFunction(
    name="abs-mouse", report_desc=_mouse(_ABS_AXES), report_length=5, protocol=0, subclass=0
)
# Boot mouse protocol: the first three bytes (buttons, dx, dy) are what a BIOS reads.
REL_MOUSE = HidFunction(
    name="rel-mouse", report_desc=_mouse(_REL_AXES), report_length=4, protocol=2, subclass=1
)

#: All functions, in the order they become hidg0, hidg1, hidg2 in the default gadget.
HID_FUNCTIONS: tuple[HidFunction, ...] = (KEYBOARD, ABS_MOUSE, REL_MOUSE)
_BY_NAME = {f.name: f for f in HID_FUNCTIONS}


def hid_function(name: str) -> HidFunction:
    """Look up a function by name; ValueError listing the known names otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(
            f"unknown HID function {name!r}; known: {', '.join(sorted(_BY_NAME))}"
        ) from None
