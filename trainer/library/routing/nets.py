"""Small actor-critic networks for MiniGrid's 7x7x3 symbolic view, and the soft mixture.

Every network maps a float batch (B, 7, 7, 3) to ``(log_probs, value)``; log-probabilities
(not raw logits) so that mixtures of experts stay exact in log space. Other observations bring
their own networks of the same contract through a ``NetFactory``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

# Largest index per channel of minigrid's symbolic image (object, colour, state).
_SCALE = torch.tensor([10.0, 5.0, 2.0])


def grid_tensor(obs: np.ndarray) -> torch.Tensor:
    """uint8 (..., 7, 7, 3) observations as a normalised float batch."""
    x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
    if x.ndim == 3:
        x = x.unsqueeze(0)
    return x / _SCALE


class GridActorCritic(nn.Module):
    """conv(16, 2x2) -> conv(32, 2x2) -> linear(hidden) with policy and value heads."""

    def __init__(self, n_out: int, hidden: int = 64, view: int = 7) -> None:
        super().__init__()
        side = view - 2
        self.body = nn.Sequential(
            nn.Conv2d(3, 16, 2), nn.ReLU(), nn.Conv2d(16, 32, 2), nn.ReLU(), nn.Flatten(),
            nn.Linear(32 * side * side, hidden), nn.Tanh(),
        )
        self.pi = nn.Linear(hidden, n_out)
        self.v = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(x.permute(0, 3, 1, 2))
        return torch.log_softmax(self.pi(h), dim=-1), self.v(h).squeeze(-1)


NetFactory = Callable[[int, int], tuple[nn.Module, list[nn.Module]]]


def grid_nets(k: int, n_actions: int) -> tuple[nn.Module, list[nn.Module]]:
    """A router (``k`` outputs) and ``k`` experts (``n_actions`` outputs) for the grid view;
    any factory of this shape (``NetFactory``) gives the routers their networks."""
    return GridActorCritic(k), [GridActorCritic(n_actions) for _ in range(k)]


class SoftMixture(nn.Module):
    """pi_mix(a|s) = sum_i w_i(s) pi_i(a|s), w = softmax(router logits) (top-k renormalised).

    The value is the router's value head. With ``top_k`` only the k highest-weight experts are
    evaluated per sample at inference (``forward`` evaluates all K in training so every expert
    gets gradients through its weight; weights outside the top-k are exactly zero).
    """

    def __init__(self, router: GridActorCritic, experts: list[GridActorCritic],
                 top_k: int | None = None) -> None:
        super().__init__()
        if top_k is not None and not 1 <= top_k <= len(experts):
            raise ValueError(f"top_k={top_k} is outside 1..{len(experts)}")
        self.router = router
        self.experts = nn.ModuleList(experts)
        self.top_k = top_k

    def weights(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log mixture weights (B, K) and the router's value (B,)."""
        log_w, value = self.router(x)
        if self.top_k is not None and self.top_k < log_w.shape[-1]:
            keep = torch.topk(log_w, self.top_k, dim=-1).indices
            masked = torch.full_like(log_w, float("-inf")).scatter(-1, keep, log_w.gather(-1, keep))
            log_w = torch.log_softmax(masked, dim=-1)
        return log_w, value

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        log_w, value = self.weights(x)
        log_pis = torch.stack([e(x)[0] for e in self.experts], dim=1)  # (B, K, A)
        return torch.logsumexp(log_w.unsqueeze(-1) + log_pis, dim=1), value

    @torch.no_grad()
    def act_one(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
        """Inference for one sample, running only experts with nonzero weight.

        Returns (log_probs (A,), weights (K,), experts evaluated).
        """
        log_w, _ = self.weights(x)
        w = log_w[0].exp()
        active = torch.nonzero(w > 0).flatten().tolist()
        mix = torch.logsumexp(torch.stack([log_w[0, i] + self.experts[i](x)[0][0]
                                           for i in active]), dim=0)
        return mix, w, len(active)
