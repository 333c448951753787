"""Mappings from RL action spaces to HID reports.

Each mapping turns one action into the reports to send, in order, to one HID function.
Actions arrive as Python or numpy scalars/arrays; anything out of range or of the wrong shape
raises ValueError naming the field, the value and the allowed range.

Key codes are Keyboard/Keypad page (0x07) usages from the HID Usage Tables 1.12, section 10:
Right 0x4F, Left 0x50, Down 0x51, Up 0x52, ``a`` 0x04, ``b`` 0x05. A mapping's keys are checked
when it is built (:func:`check_keys`): each a key usage 0x04..0x65, none twice, no modifier
usage (0xE0..0xE7 are bits of the modifier byte, not key slots).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from device.hid.descriptors import (
    ABS_AXIS_MAX,
    ABS_MOUSE,
    KEYBOARD,
    KEYCODE_MAX,
    REL_AXIS_MAX,
    REL_MOUSE,
)
from device.hid.reports import (
    FIRST_KEYCODE,
    AbsMouseReport,
    KeyboardReport,
    RelMouseReport,
    check_int,
)

KEY_A, KEY_B = 0x04, 0x05
KEY_RIGHT, KEY_LEFT, KEY_DOWN, KEY_UP = 0x4F, 0x50, 0x51, 0x52
BUTTON_LEFT = 0x01
MODIFIER_FIRST, MODIFIER_LAST = 0xE0, 0xE7
POINTER_BUTTONS = ("none", "click", "drag")


def check_keys(mapping: str, keys: Sequence[tuple[str, object]]) -> None:
    """Refuse, with one line naming the mapping, the key and the rule, a key that is a
    modifier usage, not a key usage, or given twice. ``keys`` is (field, usage) pairs."""
    seen: dict[int, str] = {}
    for field, k in keys:
        if isinstance(k, bool) or not isinstance(k, int):
            raise ValueError(f"mapping {mapping!r}: {field} = {k!r} is not an integer key usage")
        if MODIFIER_FIRST <= k <= MODIFIER_LAST:
            raise ValueError(
                f"mapping {mapping!r}: {field} = 0x{k:02X} is a modifier usage "
                f"(0x{MODIFIER_FIRST:02X}..0x{MODIFIER_LAST:02X}); key slots take key usages "
                f"0x{FIRST_KEYCODE:02X}..0x{KEYCODE_MAX:02X}")
        if not FIRST_KEYCODE <= k <= KEYCODE_MAX:
            raise ValueError(f"mapping {mapping!r}: {field} = 0x{k:02X} is not a key usage "
                             f"(0x{FIRST_KEYCODE:02X}..0x{KEYCODE_MAX:02X})")
        if k in seen:
            raise ValueError(f"mapping {mapping!r}: {field} = 0x{k:02X} repeats {seen[k]}; "
                             "each key may appear once")
        seen[k] = field


def _scalar(field: str, action: object, n: int) -> int:
    arr = np.asarray(action)
    if arr.shape not in ((), (1,)):
        raise ValueError(f"{field} has shape {arr.shape}, expected a scalar in 0..{n - 1}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{field}={action!r} is not an integer (range 0..{n - 1})")
    return check_int(field, int(arr.reshape(())), 0, n - 1)


@dataclass(frozen=True)
class RelativeNudgeMapping:
    """Discrete(6): 0 none, 1 up, 2 down, 3 left, 4 right, 5 left click.

    A nudge is one relative report of ``step`` counts; a click is button-down then button-up
    with no motion, so the host sees a complete click within one decision.
    """

    step: int = 10

    name = "nudge"
    function = REL_MOUSE
    n = 6
    NAMES = ("none", "up", "down", "left", "right", "click")

    def __post_init__(self) -> None:
        check_int("step", self.step, 1, REL_AXIS_MAX)

    def __call__(self, action: object) -> list[RelMouseReport]:
        a = _scalar("action", action, self.n)
        s = self.step
        if a == 5:
            return [RelMouseReport(buttons=BUTTON_LEFT), RelMouseReport()]
        dx, dy = ((0, 0), (0, -s), (0, s), (-s, 0), (s, 0))[a]
        return [RelMouseReport(dx=dx, dy=dy)]


@dataclass(frozen=True)
class DiscreteKeyMapping:
    """Discrete(n): action i taps key ``keys[i]`` (key down, then all keys up).

    For tasks driven by single key presses, such as CartPole with Left/Right.
    """

    keys: tuple[int, ...] = (KEY_LEFT, KEY_RIGHT)

    name = "keys"
    function = KEYBOARD

    def __post_init__(self) -> None:
        if not self.keys:
            raise ValueError(f"mapping {self.name!r}: keys is empty; it needs at least one key")
        check_keys(self.name, [(f"keys[{i}]", k) for i, k in enumerate(self.keys)])

    @property
    def n(self) -> int:
        return len(self.keys)

    def __call__(self, action: object) -> list[KeyboardReport]:
        a = _scalar("action", action, self.n)
        return [KeyboardReport(keys=(self.keys[a],)), KeyboardReport()]


@dataclass(frozen=True)
class WindowMove:
    """The task's window moved or resized on the host's screen, or the screen changed mode.

    ``reference`` is the window's crop (x, y, width, height, screen pixels) on a screen of
    ``reference_screen`` (width, height) when the policy's pointer targets were fixed (the
    device's first frame); ``current`` and ``current_screen`` are where it is now. A point
    aimed at the reference window maps to the same place in the current one: its position
    relative to the window is kept, scaled with the window's size. Absolute HID positions are
    fractions of the screen (the host puts fraction f at pixel f * (size - 1)), so a mode
    change alone moves every target too.
    """

    reference: tuple[int, int, int, int]
    reference_screen: tuple[int, int]
    current: tuple[int, int, int, int]
    current_screen: tuple[int, int]

    def __call__(self, fx: float, fy: float) -> tuple[float, float]:
        """The screen fractions (0..1) ``(fx, fy)`` aimed at the reference window, for the
        current window (clipped to the screen)."""
        out = []
        for f, axis in ((fx, 0), (fy, 1)):
            start, size = self.reference[axis], self.reference[axis + 2]
            now_start, now_size = self.current[axis], self.current[axis + 2]
            inside = (f * (self.reference_screen[axis] - 1) - start) / size
            pixel = now_start + inside * now_size
            out.append(min(max(pixel / (self.current_screen[axis] - 1), 0.0), 1.0))
        return out[0], out[1]


@dataclass(frozen=True)
class AbsolutePointerMapping:
    """Box(low, high, shape=(2,)) -> absolute pointer position; ``low`` is -1.0 or 0.0.

    The ends of the box map to 0 and ABS_AXIS_MAX, rounding to the nearest logical unit.
    ``button`` adds a third action value for the left button: ``"click"`` clicks (move, press,
    release) where it is above the middle of the box; ``"drag"`` holds the button down while
    it is above the middle, so the pointer drags until a step lets it go. With ``window`` (a
    :class:`WindowMove`) the position is first carried to where the task's window is now.
    """

    low: float = -1.0
    high: float = 1.0
    button: str = "none"
    window: WindowMove | None = None

    name = "absolute"
    function = ABS_MOUSE

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(
                f"box bounds low={self.low}, high={self.high} must be finite with low<high"
            )
        if self.button not in POINTER_BUTTONS:
            raise ValueError(f"mapping 'absolute': button = {self.button!r}: must be one of "
                             f"{', '.join(POINTER_BUTTONS)}")

    @property
    def shape(self) -> tuple[int]:
        return (2,) if self.button == "none" else (3,)

    def __call__(self, action: object) -> list[AbsMouseReport]:
        arr = np.asarray(action, dtype=np.float64)
        if arr.shape != self.shape:
            raise ValueError(f"action has shape {arr.shape}, expected {self.shape}")
        values = []
        for name, v in zip(("x", "y", "button"), arr.tolist(), strict=False):
            if not (self.low <= v <= self.high):  # also rejects NaN
                raise ValueError(f"action {name}={v} out of range {self.low}..{self.high}")
            values.append(v)
        fx, fy = ((v - self.low) / (self.high - self.low) for v in values[:2])
        if self.window is not None:
            fx, fy = self.window(fx, fy)
        x, y = (round(f * ABS_AXIS_MAX) for f in (fx, fy))
        pressed = len(values) == 3 and values[2] > (self.low + self.high) / 2
        if self.button == "click" and pressed:
            return [AbsMouseReport(x=x, y=y), AbsMouseReport(BUTTON_LEFT, x, y),
                    AbsMouseReport(x=x, y=y)]
        return [AbsMouseReport(BUTTON_LEFT if pressed else 0, x, y)]


@dataclass(frozen=True)
class KeyChordMapping:
    """MultiDiscrete([5, 2, 2]): arrow (none/up/down/left/right), key A held, key B held.

    Each action is the full keyboard state, so a key held over several steps stays down on
    the host and is released the first step it is 0.
    """

    key_a: int = KEY_A
    key_b: int = KEY_B

    name = "chord"
    function = KEYBOARD
    nvec = (5, 2, 2)
    FIELDS = ("arrow", "key_a", "key_b")
    ARROWS = (0, KEY_UP, KEY_DOWN, KEY_LEFT, KEY_RIGHT)

    def __post_init__(self) -> None:
        arrows = [(f"arrow {i}", k) for i, k in enumerate(self.ARROWS) if k]
        check_keys(self.name, [*arrows, ("key_a", self.key_a), ("key_b", self.key_b)])

    def __call__(self, action: Sequence[int] | np.ndarray) -> list[KeyboardReport]:
        arr = np.asarray(action)
        if arr.shape != (len(self.nvec),):
            raise ValueError(f"action has shape {arr.shape}, expected ({len(self.nvec)},)")
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"action={arr.tolist()} is not integer-valued")
        vals = [
            check_int(f"action[{i}] ({name})", int(v), 0, n - 1)
            for i, (name, v, n) in enumerate(zip(self.FIELDS, arr.tolist(), self.nvec, strict=True))
        ]
        keys = [self.ARROWS[vals[0]]] if vals[0] else []
        keys += [k for k, on in ((self.key_a, vals[1]), (self.key_b, vals[2])) if on]
        return [KeyboardReport(keys=tuple(keys))]


#: ``[actuator] mapping`` -> its mapping class (each names the gadget ``function`` it writes).
MAPPINGS: dict[str, type] = {m.name: m for m in (DiscreteKeyMapping, RelativeNudgeMapping,
                                                 AbsolutePointerMapping, KeyChordMapping)}


def make_mapping(name: str, **options: Any):
    """One of `MAPPINGS` by name (ValueError listing the names); ``options`` go to it."""
    if name not in MAPPINGS:
        raise ValueError(f"mapping = {name!r}: must be one of {', '.join(MAPPINGS)}")
    return MAPPINGS[name](**options)
