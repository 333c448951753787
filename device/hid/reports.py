"""Report builders and parsers for the gadget functions in :mod:`device.hid.descriptors`.

Each report type is a frozen dataclass that validates its fields on construction, encodes to
exactly ``function.report_length`` bytes and decodes back. ``released()`` gives the report a
writer sends on shutdown: nothing pressed, and for the absolute mouse the same position (a
zero report would warp the cursor to the top-left corner).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from typing import Protocol

from device.hid.descriptors import (
    ABS_AXIS_MAX,
    ABS_MOUSE,
    KEYBOARD,
    KEYBOARD_ROLLOVER,
    KEYCODE_MAX,
    MOUSE_BUTTONS,
    REL_AXIS_MAX,
    REL_AXIS_MIN,
    REL_MOUSE,
    HidFunction,
)

# Keyboard usage 0x01, ErrorRollOver: sent in every slot when more keys are down than fit.
ERROR_ROLLOVER = 0x01
FIRST_KEYCODE = 0x04  # Keyboard a and A
_BUTTON_MASK = (1 << MOUSE_BUTTONS) - 1


def check_int(field: str, value: object, lo: int, hi: int) -> int:
    """Return ``value`` as int if it is an integer in ``lo..hi``; ValueError naming it otherwise."""
    if isinstance(value, bool) or not hasattr(value, "__index__"):
        raise ValueError(f"{field}={value!r} is not an integer (range {lo}..{hi})")
    v = value.__index__()  # type: ignore[attr-defined]
    if not lo <= v <= hi:
        raise ValueError(f"{field}={v} out of range {lo}..{hi}")
    return v


class Report(Protocol):
    """What a gadget writer needs from a report."""

    function: HidFunction

    def to_bytes(self) -> bytes: ...

    def released(self) -> Report: ...


def _check_length(function: HidFunction, data: bytes) -> None:
    if len(data) != function.report_length:
        raise ValueError(
            f"{function.name} report is {len(data)} bytes, expected {function.report_length}"
        )


@dataclass(frozen=True)
class KeyboardReport:
    """Boot keyboard input report: modifier bits (0xE0..0xE7 as bits 0..7) and up to 6 keys.

    More than six keys down is the ErrorRollOver report (usage 0x01 in every slot, modifiers
    kept), as a boot keyboard reports it; the host then keeps its previous keys.
    """

    modifiers: int = 0
    keys: tuple[int, ...] = ()

    function = KEYBOARD

    def __post_init__(self) -> None:
        check_int("modifiers", self.modifiers, 0, 0xFF)
        keys = tuple(self.keys)
        if keys != (ERROR_ROLLOVER,) * KEYBOARD_ROLLOVER:
            for i, k in enumerate(keys):
                # 0x01..0x03 are error codes, not keys; 0x01 only as the all-slots rollover.
                check_int(f"keys[{i}]", k, FIRST_KEYCODE, KEYCODE_MAX)
        if len(keys) > KEYBOARD_ROLLOVER:
            keys = (ERROR_ROLLOVER,) * KEYBOARD_ROLLOVER
        object.__setattr__(self, "keys", tuple(int(k) for k in keys))

    def to_bytes(self) -> bytes:
        slots = list(self.keys) + [0] * (KEYBOARD_ROLLOVER - len(self.keys))
        return bytes([self.modifiers, 0, *slots])

    @classmethod
    def from_bytes(cls, data: bytes) -> KeyboardReport:
        """Decode; a rollover report decodes to ``keys == (ERROR_ROLLOVER,) * 6``."""
        _check_length(KEYBOARD, data)
        if ERROR_ROLLOVER in data[2:]:
            return cls(modifiers=data[0], keys=(ERROR_ROLLOVER,) * KEYBOARD_ROLLOVER)
        return cls(modifiers=data[0], keys=tuple(k for k in data[2:] if k != 0))

    @property
    def is_rollover(self) -> bool:
        return len(self.keys) == KEYBOARD_ROLLOVER and set(self.keys) == {ERROR_ROLLOVER}

    def released(self) -> KeyboardReport:
        return KeyboardReport()


@dataclass(frozen=True)
class KeyboardLeds:
    """Boot keyboard output report (host to device): LED bits."""

    num_lock: bool = False
    caps_lock: bool = False
    scroll_lock: bool = False
    compose: bool = False
    kana: bool = False

    def to_bytes(self) -> bytes:
        bits = (self.num_lock, self.caps_lock, self.scroll_lock, self.compose, self.kana)
        return bytes([sum(int(b) << i for i, b in enumerate(bits))])

    @classmethod
    def from_bytes(cls, data: bytes) -> KeyboardLeds:
        if len(data) != KEYBOARD.output_report_length:
            raise ValueError(f"LED report is {len(data)} bytes, expected 1")
        return cls(*(bool(data[0] >> i & 1) for i in range(5)))


@dataclass(frozen=True)
class AbsMouseReport:
    """Absolute pointer: button bits and X/Y in 0..ABS_AXIS_MAX (little-endian u16)."""

    buttons: int = 0
    x: int = 0
    y: int = 0

    function = ABS_MOUSE

    def __post_init__(self) -> None:
        check_int("buttons", self.buttons, 0, _BUTTON_MASK)
        check_int("x", self.x, 0, ABS_AXIS_MAX)
        check_int("y", self.y, 0, ABS_AXIS_MAX)

    def to_bytes(self) -> bytes:
        return struct.pack("<BHH", self.buttons, self.x, self.y)

    @classmethod
    def from_bytes(cls, data: bytes) -> AbsMouseReport:
        _check_length(ABS_MOUSE, data)
        buttons, x, y = struct.unpack("<BHH", data)
        return cls(buttons=buttons & _BUTTON_MASK, x=x, y=y)

    def released(self) -> AbsMouseReport:
        return replace(self, buttons=0)


@dataclass(frozen=True)
class RelMouseReport:
    """Relative mouse: button bits, dx, dy, wheel as int8 in REL_AXIS_MIN..REL_AXIS_MAX."""

    buttons: int = 0
    dx: int = 0
    dy: int = 0
    wheel: int = 0

    function = REL_MOUSE

    def __post_init__(self) -> None:
        check_int("buttons", self.buttons, 0, _BUTTON_MASK)
        for name in ("dx", "dy", "wheel"):
            check_int(name, getattr(self, name), REL_AXIS_MIN, REL_AXIS_MAX)

    def to_bytes(self) -> bytes:
        return struct.pack("<Bbbb", self.buttons, self.dx, self.dy, self.wheel)

    @classmethod
    def from_bytes(cls, data: bytes) -> RelMouseReport:
        _check_length(REL_MOUSE, data)
        buttons, dx, dy, wheel = struct.unpack("<Bbbb", data)
        # -128 is outside the descriptor's logical range; a host ignores such a field.
        clip = [0 if v < REL_AXIS_MIN else v for v in (dx, dy, wheel)]
        return cls(buttons & _BUTTON_MASK, *clip)

    def released(self) -> RelMouseReport:
        return RelMouseReport()


REPORT_TYPES: dict[str, type[KeyboardReport] | type[AbsMouseReport] | type[RelMouseReport]] = {
    KEYBOARD.name: KeyboardReport,
    ABS_MOUSE.name: AbsMouseReport,
    REL_MOUSE.name: RelMouseReport,
}


def held(report: object) -> frozenset[int]:
    """What a report holds down: the key usages of a keyboard report (its modifier bits as
    usages 0xE0..0xE7), the buttons of a mouse report (button n as 0x100 + n)."""
    keys = getattr(report, "keys", ())
    modifiers = getattr(report, "modifiers", 0)
    buttons = getattr(report, "buttons", 0)
    return frozenset((*keys, *(0xE0 + i for i in range(8) if modifiers >> i & 1),
                      *(0x100 + i + 1 for i in range(8) if buttons >> i & 1)))


def releases(before: object, after: object) -> bool:
    """Whether ``after`` lets go of something ``before`` holds (a key up, a button up)."""
    return bool(held(before) - held(after))


def decode(function: HidFunction, data: bytes) -> KeyboardReport | AbsMouseReport | RelMouseReport:
    """Decode an input report of ``function``."""
    return REPORT_TYPES[function.name].from_bytes(data)
