"""Pretraining the units: specialists by KL distillation on their regime's data, the router by
cross-entropy on the smoothed regime labels.

Specialist k minimises E_{o ~ D_k} KL(pi_T(.|o) || pi_k(.|o)). Inverse-frequency weighting:
minibatches draw each sample with probability proportional to 1 / |D_{z}|, so every regime's
specialist sees the same amount of data per update however rare its regime. A monolithic
student is the case of one regime holding every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trainer.routing.nets import GridActorCritic, grid_tensor


@dataclass(frozen=True)
class DistillConfig:
    """Optimiser settings of a pretraining run (``updates``: minibatch steps)."""

    updates: int = 1500
    batch: int = 256
    lr: float = 1e-3
    seed: int = 0


def kl_teacher_student(teacher_logp: torch.Tensor, student_logp: torch.Tensor) -> torch.Tensor:
    """Per-sample KL(pi_T || pi_S) from log-probabilities (B, A)."""
    p = teacher_logp.exp()
    return (p * (teacher_logp - student_logp)).sum(-1)


def inverse_frequency(labels: np.ndarray, k: int) -> np.ndarray:
    """Sampling probabilities p_i proportional to 1 / |{j : z_j = z_i}| (sum to one)."""
    counts = np.bincount(labels, minlength=k).astype(np.float64)
    w = 1.0 / counts[labels]
    return w / w.sum()


def distill_specialists(nets: list[GridActorCritic], obs: np.ndarray, teacher_logp: np.ndarray,
                        labels: np.ndarray, cfg: DistillConfig) -> list[float]:
    """Train ``nets[k]`` on the frames labelled k; returns the final mean KL per specialist."""
    k = len(nets)
    x_all = grid_tensor(obs)
    t_all = torch.as_tensor(teacher_logp, dtype=torch.float32)
    z_all = torch.as_tensor(labels, dtype=torch.int64)
    p = inverse_frequency(labels, k)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam([q for n in nets for q in n.parameters()], lr=cfg.lr)
    last = np.zeros(k)
    for _ in range(cfg.updates):
        idx = torch.as_tensor(rng.choice(len(labels), cfg.batch, p=p))
        x, t, z = x_all[idx], t_all[idx], z_all[idx]
        loss = torch.zeros(())
        for j in range(k):
            sel = z == j
            if sel.any():
                kl = kl_teacher_student(t[sel], nets[j](x[sel])[0]).mean()
                loss = loss + kl
                v = float(kl.detach())
                last[j] = 0.9 * last[j] + 0.1 * v if last[j] else v
        opt.zero_grad()
        loss.backward()
        opt.step()
    return last.tolist()


def train_router(net: GridActorCritic, obs: np.ndarray, labels: np.ndarray,
                 cfg: DistillConfig) -> float:
    """Cross-entropy of ``net``'s log-probabilities on the regime labels; returns accuracy."""
    x_all = grid_tensor(obs)
    z_all = torch.as_tensor(labels, dtype=torch.int64)
    rng = np.random.default_rng(cfg.seed + 1)
    torch.manual_seed(cfg.seed + 1)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    for _ in range(cfg.updates):
        idx = torch.as_tensor(rng.integers(0, len(labels), cfg.batch))
        loss = torch.nn.functional.nll_loss(net(x_all[idx])[0], z_all[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = torch.cat([net(x_all[i:i + 4096])[0].argmax(-1)
                          for i in range(0, len(x_all), 4096)])
    return float((pred == z_all).float().mean())
