"""A minimal PPO update and advantage estimators for step and call-level (SMDP) data.

Call-level transitions (s_call, i, r_call, done, s_return, dt) are discounted by gamma^dt:
delta = r_call + gamma^dt V(s_return) (1 - done) - V(s_call), A = delta + (gamma lambda)^dt A'.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class PPOConfig:
    """Thesis section 5.7.4 hyperparameters (epochs, clip, coefficients, lr)."""

    lr: float = 3e-4
    eps: float = 1e-5
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    epochs: int = 4
    minibatch: int = 64


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, dones: np.ndarray,
        seg_end: np.ndarray, gamma: float, lam: float, dt: np.ndarray | None = None
        ) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns over consecutive transitions.

    ``seg_end[t]`` marks the last transition of a segment (bootstrapped from
    ``next_values[t]`` unless ``dones[t]``); inside a segment transition ``t+1`` follows ``t``.
    ``dt`` (call durations) turns gamma into gamma^dt for call-level data.
    """
    n = len(rewards)
    adv = np.zeros(n, dtype=np.float64)
    steps = np.ones(n) if dt is None else np.asarray(dt, dtype=np.float64)
    next_adv = 0.0
    for t in reversed(range(n)):
        g = gamma ** steps[t]
        if seg_end[t]:
            nv, next_adv = next_values[t], 0.0
        else:
            nv = values[t + 1]
        live = 1.0 - float(dones[t])
        delta = rewards[t] + g * nv * live - values[t]
        next_adv = delta + (gamma * lam) ** steps[t] * next_adv * live
        adv[t] = next_adv
    return adv, adv + values


@dataclass
class Batch:
    """On-policy samples for one network."""

    obs: torch.Tensor
    actions: torch.Tensor
    old_logp: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def ppo_update(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    cfg: PPOConfig,
    generator: torch.Generator,
    extra_loss: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> dict[str, float]:
    """Clipped-surrogate PPO epochs over ``batch``; ``net(obs) -> (log_probs, value)``.

    ``extra_loss(probs)`` (e.g. the anti-collapse penalty) is added on every minibatch.
    """
    n = len(batch)
    if n == 0:
        return {}
    adv = batch.advantages
    if n > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "extra": 0.0}
    updates = 0
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, cfg.minibatch):
            idx = order[start:start + cfg.minibatch]
            log_probs, value = net(batch.obs[idx])
            logp = log_probs.gather(-1, batch.actions[idx].unsqueeze(-1)).squeeze(-1)
            ratio = torch.exp(logp - batch.old_logp[idx])
            a = adv[idx]
            pg = -torch.min(ratio * a, torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * a).mean()
            vf = ((value - batch.returns[idx]) ** 2).mean()
            probs = log_probs.exp()
            ent = -(probs * torch.where(probs > 0, log_probs, 0.0)).sum(-1).mean()
            loss = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
            extra = extra_loss(probs) if extra_loss is not None else None
            if extra is not None:
                loss = loss + extra
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            optimizer.step()
            stats["policy_loss"] += float(pg.detach())
            stats["value_loss"] += float(vf.detach())
            stats["entropy"] += float(ent.detach())
            stats["extra"] += float(extra.detach()) if extra is not None else 0.0
            updates += 1
    return {k: v / updates for k, v in stats.items()}
