"""Router regularisers (thesis section 5.7.2): the usage-threshold anti-collapse penalty and the
switching penalty.

Anti-collapse: with ``u_k`` the router's mean probability of specialist ``k`` over a batch,

    L_ac = coef * sum_k [ w_under * max(0, u_min - u_k)^2 + w_over * max(0, u_k - u_max)^2 ]

with the thesis's u_min = 0.10, u_max = 0.40, w_under = 5, w_over = 10, coef = 5. The penalty is
zero while every specialist's usage stays inside [u_min, u_max].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class UsagePenalty:
    """Usage-threshold anti-collapse penalty on a batch of router distributions."""

    u_min: float = 0.10
    u_max: float = 0.40
    w_under: float = 5.0
    w_over: float = 10.0
    coef: float = 5.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.u_min <= self.u_max <= 1.0:
            raise ValueError(f"usage bounds u_min={self.u_min}, u_max={self.u_max} are not "
                             "ordered within [0, 1]")

    def __call__(self, probs: torch.Tensor) -> torch.Tensor:
        """``probs`` is (batch, K) router probabilities; returns the scalar penalty."""
        usage = probs.mean(dim=0)
        under = torch.clamp(self.u_min - usage, min=0.0) ** 2
        over = torch.clamp(usage - self.u_max, min=0.0) ** 2
        return self.coef * (self.w_under * under + self.w_over * over).sum()


def switching_penalty(previous: int | None, chosen: int, coef: float) -> float:
    """Reward adjustment at a delegation boundary: ``-coef`` when the router switches unit."""
    return -coef if previous is not None and chosen != previous else 0.0
