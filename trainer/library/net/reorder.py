"""Reordering as a toxic of its own: some packets are held back so later ones overtake them.

``Reorder(p, hold_ms)``: each packet, independently with probability ``p``, leaves the stage
``hold_ms`` late; the others pass at once. Put after a link's delay (``LinkModel.extra``), a
held packet arrives behind the ones sent up to ``hold_ms`` after it, as netem's ``reorder``
does; a newest-wins receiver then counts it stale (``trainer.library.net.channel``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trainer.library.net.models import BLOCK_SIZE, block_sampler, check_range


class _ReorderStage:
    __slots__ = ("_held", "_hold_ms")

    def __init__(self, held, hold_ms: float) -> None:
        self._held = held
        self._hold_ms = hold_ms

    def __call__(self, t_ms: float, bits: float) -> float | None:
        return t_ms + self._hold_ms if self._held() else t_ms

    def clear(self) -> None:
        pass


@dataclass(frozen=True)
class Reorder:
    """Hold each packet back ``hold_ms`` with probability ``p``, independently."""

    p: float
    hold_ms: float

    def __post_init__(self) -> None:
        check_range("Reorder.p", self.p, 0.0, 1.0)
        check_range("Reorder.hold_ms", self.hold_ms, 0.0)

    def start(self, rng: np.random.Generator) -> _ReorderStage:
        p = float(self.p)
        held = block_sampler(lambda: (rng.random(BLOCK_SIZE) < p).tolist())
        return _ReorderStage(held, float(self.hold_ms))
