"""A MultiDiscrete([5, 2, 2]) environment as the host computer, played through the device's
key-chord keyboard (`device.hid.mapping.KeyChordMapping`).

The chord mapping writes one keyboard report per action, the whole keyboard state: the arrow
held (none/up/down/left/right) and whether keys A and B are held. So each keyboard report the
host receives is one env step, its action decoded back from the keys held after that report
(`chord_action`); a report that repeats the previous keys is a step too. Any environment
meeting the ENV-CRAFT interface is such an env; this layer takes it as an argument and knows
nothing of how it was made.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from device.hid.host import EmulatedHost
from device.hid.mapping import KeyChordMapping
from device.hid.reports import AbsMouseReport, KeyboardReport, RelMouseReport
from trainer.hosts.emulation.gym_host import GymHost

ACTIONS_KEPT = 1024
"""The latest decoded actions a host keeps in ``actions`` (for inspection): once it holds
twice this many the older ones are dropped."""


@dataclass
class KeyStateHost(EmulatedHost):
    """An emulated host that also records the keys held after each keyboard report, in
    order (``held``; the reader takes and trims them)."""

    held: list[frozenset[int]] = field(default_factory=list)

    def apply(self, report: KeyboardReport | AbsMouseReport | RelMouseReport) -> None:
        super().apply(report)
        if isinstance(report, KeyboardReport):
            self.held.append(self.keys)


def chord_action(keys: frozenset[int], mapping: KeyChordMapping) -> np.ndarray:
    """The MultiDiscrete action (arrow, a, b) whose chord holds ``keys``: the arrow is the
    first of ``mapping.ARROWS`` held (none if no arrow key is), A and B whether their keys
    are held; other keys are ignored."""
    arrow = next((i for i, k in enumerate(mapping.ARROWS) if k and k in keys), 0)
    return np.array([arrow, int(mapping.key_a in keys), int(mapping.key_b in keys)],
                    dtype=np.int64)


@dataclass
class ChordHost(GymHost):
    """Steps ``env`` (action space MultiDiscrete([5, 2, 2])) once per keyboard report read
    from the gadget FIFO, with the action the held keys spell under ``mapping``; ``actions``
    keeps the latest decoded actions, oldest first."""

    mapping: KeyChordMapping = field(default_factory=KeyChordMapping)
    actions: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        nvec = getattr(self.env.action_space, "nvec", None)
        if nvec is None or tuple(int(n) for n in np.ravel(nvec)) != self.mapping.nvec:
            raise ValueError(f"env action space {self.env.action_space}: the chord host plays "
                             f"MultiDiscrete({list(self.mapping.nvec)})")
        super().__post_init__()

    def _new_hid(self) -> KeyStateHost:
        return KeyStateHost()

    def pump(self) -> int:
        """Read the reports waiting in the gadget FIFO and step once per keyboard report;
        returns the steps taken."""
        self.endpoint.poll()
        hid: KeyStateHost = self.hid  # type: ignore[assignment]
        held = hid.held[:]
        del hid.held[:len(held)]
        del hid.events[:]  # edges are not used here; keep the list short
        for keys in held:
            a = chord_action(keys, self.mapping)
            self.actions.append(a)
            self.step(a)
        if len(self.actions) >= 2 * ACTIONS_KEPT:
            del self.actions[:-ACTIONS_KEPT]
        return len(held)
