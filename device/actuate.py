"""Action sinks: where the device puts each decision (HID gadget, CAN bus, a callback)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from device.hid.gadget import HidGadgetWriter, SendResult
from device.hid.mapping import (
    AbsolutePointerMapping,
    DiscreteKeyMapping,
    KeyChordMapping,
    RelativeNudgeMapping,
)

MAPPINGS: dict[str, Callable[[], object]] = {
    "keys": DiscreteKeyMapping,
    "nudge": RelativeNudgeMapping,
    "absolute": AbsolutePointerMapping,
    "chord": KeyChordMapping,
}


def make_mapping(name: str):
    """One of `MAPPINGS` by name (ValueError listing the names)."""
    if name not in MAPPINGS:
        raise ValueError(f"mapping = {name!r}: must be one of {', '.join(MAPPINGS)}")
    return MAPPINGS[name]()


@dataclass
class HidActionSink:
    """Turns each action into HID reports through `mapping` and writes them to the gadget."""

    mapping: Callable[[object], list]
    writer: HidGadgetWriter
    results: dict[str, int] = field(default_factory=dict)

    def __call__(self, action: object) -> None:
        for report in self.mapping(action):
            result: SendResult = self.writer.send(report)
            self.results[result.name] = self.results.get(result.name, 0) + 1

    def close(self) -> None:
        self.writer.close()
