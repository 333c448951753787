"""Pretraining the units: specialists by KL distillation on their regime's data, the router by
cross-entropy on the smoothed regime labels; with ``returns`` given, each network's value head
also regresses the teacher's discounted return to go (0.5 MSE), so PPO fine-tuning starts from
fitted critics instead of random ones.

Specialist k minimises E_{o ~ D_k} KL(pi_T(.|o) || pi_k(.|o)). Inverse-frequency weighting:
minibatches draw each sample with probability proportional to 1 / |D_{z}|, so every regime's
specialist sees the same amount of data per update however rare its regime. A monolithic
student is the case of one regime holding every frame.

With ``specialist_data = "calls"`` the specialists' datasets follow execution instead: the
engine calls a specialist at steps 0, H, 2H, ... of an episode (``k_min = k_max = H``) and lets
it act H steps whatever regime the next frames belong to, so D_k is every frame of the teacher's
episodes that falls inside a call the pretrained router makes to k (:func:`call_labels`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from trainer.library.routing.nets import GridActorCritic, grid_tensor


@dataclass(frozen=True)
class PretrainConfig:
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


def call_labels(router_choice: np.ndarray, t: np.ndarray, horizon: int) -> np.ndarray:
    """Per frame, the specialist that fixed-horizon calls along the recorded episodes run it
    with: ``router_choice`` at the call's first frame, the latest step ``t - t % horizon`` of
    the same episode. Frames are whole episodes in order (``t`` counts 0, 1, ... in each)."""
    if horizon < 1:
        raise ValueError(f"horizon = {horizon}: below the limit 1")
    starts = np.arange(len(t)) - t % horizon
    return np.asarray(router_choice)[starts]


def predict_regimes(net: GridActorCritic, obs: np.ndarray) -> np.ndarray:
    """``net``'s most likely label for every frame."""
    x_all = grid_tensor(obs)
    with torch.no_grad():
        return torch.cat([net(x_all[i:i + 4096])[0].argmax(-1)
                          for i in range(0, len(x_all), 4096)]).numpy()


def value_loss(values: torch.Tensor, returns: torch.Tensor | None) -> torch.Tensor:
    """0.5 * MSE of a value head on the returns (zero without returns)."""
    if returns is None:
        return torch.zeros(())
    return 0.5 * torch.mean((values - returns) ** 2)


def distill_specialists(nets: list[GridActorCritic], obs: np.ndarray, teacher_logp: np.ndarray,
                        labels: np.ndarray, cfg: PretrainConfig,
                        returns: np.ndarray | None = None) -> list[float]:
    """Train ``nets[k]`` on the frames labelled k; returns the final mean KL per specialist."""
    k = len(nets)
    x_all = grid_tensor(obs)
    t_all = torch.as_tensor(teacher_logp, dtype=torch.float32)
    z_all = torch.as_tensor(labels, dtype=torch.int64)
    g_all = None if returns is None else torch.as_tensor(returns, dtype=torch.float32)
    p = inverse_frequency(labels, k)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam([q for n in nets for q in n.parameters()], lr=cfg.lr)
    last = np.zeros(k)
    for _ in range(cfg.updates):
        idx = torch.as_tensor(rng.choice(len(labels), cfg.batch, p=p))
        x, t, z = x_all[idx], t_all[idx], z_all[idx]
        g = None if g_all is None else g_all[idx]
        loss = torch.zeros(())
        for j in range(k):
            sel = z == j
            if sel.any():
                logp, values = nets[j](x[sel])
                kl = kl_teacher_student(t[sel], logp).mean()
                loss = loss + kl + value_loss(values, None if g is None else g[sel])
                v = float(kl.detach())
                last[j] = 0.9 * last[j] + 0.1 * v if last[j] else v
        opt.zero_grad()
        loss.backward()
        opt.step()
    return last.tolist()


def train_router(net: GridActorCritic, obs: np.ndarray, labels: np.ndarray,
                 cfg: PretrainConfig, returns: np.ndarray | None = None) -> float:
    """Cross-entropy of ``net``'s log-probabilities on the regime labels; returns accuracy."""
    x_all = grid_tensor(obs)
    z_all = torch.as_tensor(labels, dtype=torch.int64)
    g_all = None if returns is None else torch.as_tensor(returns, dtype=torch.float32)
    rng = np.random.default_rng(cfg.seed + 1)
    torch.manual_seed(cfg.seed + 1)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    for _ in range(cfg.updates):
        idx = torch.as_tensor(rng.integers(0, len(labels), cfg.batch))
        logp, values = net(x_all[idx])
        loss = torch.nn.functional.nll_loss(logp, z_all[idx]) + value_loss(
            values, None if g_all is None else g_all[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float((torch.as_tensor(predict_regimes(net, obs)) == z_all).float().mean())
