"""Rule units of the shipped module library (``trainer/services/host_daemon/modules``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from trainer.library.graph.decision import Context, Decision


def lean_switch(*, angle_deg: float = 1.0) -> Callable[[Any, Context], Decision]:
    """Delegate to the first callee while |pole angle| > ``angle_deg``, else to the last.

    With one callee it always delegates to it, so a two-unit graph (this unit and one worker)
    is a valid graph.
    """
    limit = math.radians(angle_deg)

    def decide(obs: Any, ctx: Context) -> Decision:
        if not ctx.successors:
            raise ValueError(f"unit {ctx.unit!r}: lean_switch needs at least one callee")
        lean = abs(float(obs[2])) > limit
        return Decision.delegate(ctx.successors[0] if lean else ctx.successors[-1])

    return decide
