"""Networks of synthesised graphs: the grid actor-critic on raw MiniGrid codes, parameter counts.

Units are ``trainer.library.routing.nets.GridActorCritic`` networks trained on normalised input
(``grid_tensor``). For a ``graph.toml`` torch unit, which feeds raw observations, ``grid_unit``
builds ``RawGridActorCritic``: the same parameters (same state-dict keys), normalising itself.
"""

from __future__ import annotations

import torch

from trainer.library.routing.nets import _SCALE, GridActorCritic


class RawGridActorCritic(GridActorCritic):
    """GridActorCritic that takes raw (B, 7, 7, 3) MiniGrid codes and normalises them."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return super().forward(x / _SCALE)


def grid_unit(n_out: int, hidden: int = 64) -> RawGridActorCritic:
    """Module factory named by the ``entry`` of a synthesised graph's torch units."""
    return RawGridActorCritic(int(n_out), int(hidden))


def param_count(net: torch.nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def matched_hidden(target: int, n_out: int) -> int:
    """The hidden width whose GridActorCritic has the parameter count closest to ``target``."""
    def count(h: int) -> int:
        return param_count(GridActorCritic(n_out, h))

    lo, hi = 1, 4096
    while lo < hi:
        mid = (lo + hi) // 2
        if count(mid) < target:
            lo = mid + 1
        else:
            hi = mid
    return min((lo - 1, lo), key=lambda h: abs(count(max(1, h)) - target)) or 1
