"""An emulated USB host: decodes gadget reports and keeps the state a real host would.

The cursor is in screen pixels for a given screen size. Absolute reports map the logical
range 0..ABS_AXIS_MAX onto 0..size-1 the way desktop compositors do; relative reports move
the cursor and clamp at the screen edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from device.hid.descriptors import ABS_AXIS_MAX, HidFunction
from device.hid.reports import AbsMouseReport, KeyboardReport, RelMouseReport, decode


@dataclass(frozen=True)
class HostEvent:
    """An edge the host saw: ``kind`` is key_down/key_up/button_down/button_up/scroll."""

    kind: str
    code: int


@dataclass
class EmulatedHost:
    """Host-side state fed by raw report bytes via :meth:`receive`."""

    width: int = 1920
    height: int = 1080
    x: int = 0
    y: int = 0
    buttons: int = 0
    modifiers: int = 0
    keys: frozenset[int] = frozenset()
    scroll: int = 0
    events: list[HostEvent] = field(default_factory=list)
    reports: int = 0

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"screen size {self.width}x{self.height} must be at least 1x1")

    def receive(self, function: HidFunction, data: bytes) -> None:
        """Decode one input report of ``function`` and apply it."""
        self.apply(decode(function, data))

    def apply(self, report: KeyboardReport | AbsMouseReport | RelMouseReport) -> None:
        """Apply an already decoded report."""
        self.reports += 1
        if isinstance(report, KeyboardReport):
            self._keyboard(report)
        elif isinstance(report, AbsMouseReport):
            self.x = round(report.x * (self.width - 1) / ABS_AXIS_MAX)
            self.y = round(report.y * (self.height - 1) / ABS_AXIS_MAX)
            self._buttons(report.buttons)
        else:
            self.x = min(max(self.x + report.dx, 0), self.width - 1)
            self.y = min(max(self.y + report.dy, 0), self.height - 1)
            if report.wheel:
                self.scroll += report.wheel
                self.events.append(HostEvent("scroll", report.wheel))
            self._buttons(report.buttons)

    def release_all(self) -> None:
        """What a host does on disconnect: everything up."""
        self._keyboard(KeyboardReport())
        self._buttons(0)

    def clicks(self, button: int = 1) -> int:
        """How many times ``button`` (1-based) went down."""
        return sum(1 for e in self.events if e == HostEvent("button_down", button))

    def _buttons(self, buttons: int) -> None:
        changed = buttons ^ self.buttons
        for bit in range(8):
            if changed >> bit & 1:
                kind = "button_down" if buttons >> bit & 1 else "button_up"
                self.events.append(HostEvent(kind, bit + 1))
        self.buttons = buttons

    def _keyboard(self, report: KeyboardReport) -> None:
        if report.is_rollover:
            return  # phantom state: a host keeps the previous keys
        mods = report.modifiers
        held = {0xE0 + i for i in range(8) if mods >> i & 1}
        before = {0xE0 + i for i in range(8) if self.modifiers >> i & 1} | set(self.keys)
        now = held | set(report.keys)
        self.events.extend(HostEvent("key_up", k) for k in sorted(before - now))
        self.events.extend(HostEvent("key_down", k) for k in sorted(now - before))
        self.modifiers = mods
        self.keys = frozenset(report.keys)
