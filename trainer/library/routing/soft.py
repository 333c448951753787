"""Soft routing comparators: a per-step mixture of all K experts (soft MoE) or of the top k.

Trained end to end with PPO on pi_mix (one network, one rollout buffer); evaluation records the
mixture weights of every step for the routing metrics.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from trainer.library.routing.nets import NetFactory, SoftMixture, grid_nets, grid_tensor
from trainer.library.routing.ppo import Batch, PPOConfig, gae, ppo_update
from trainer.library.routing.routing_metrics import RoutingMetrics, soft_metrics


@dataclass
class SoftConfig:
    """One soft-routing run (``top_k=None``: the full mixture)."""

    k: int = 6
    top_k: int | None = None
    steps: int = 40_000
    n_steps: int = 1024
    seed: int = 0
    ppo: PPOConfig = field(default_factory=PPOConfig)


class SoftRouting:
    """A SoftMixture policy and its PPO training loop."""

    def __init__(self, env_fn: Callable[[], Any], cfg: SoftConfig,
                 to_tensor: Callable[[np.ndarray], torch.Tensor] = grid_tensor,
                 make_nets: NetFactory = grid_nets) -> None:
        self.cfg = cfg
        self.env = env_fn()
        torch.manual_seed(cfg.seed)
        self._gen = torch.Generator().manual_seed(cfg.seed)
        n_actions = int(self.env.action_space.n)
        self.net = SoftMixture(*make_nets(cfg.k, n_actions), cfg.top_k)
        self.to_tensor = to_tensor
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.ppo.lr, eps=cfg.ppo.eps)
        self.history: list[dict[str, float]] = []

    def train(self, progress: Callable[[dict[str, float]], None] | None = None) -> None:
        """PPO on the mixture policy until ``cfg.steps`` environment steps."""
        cfg, ppo = self.cfg, self.cfg.ppo
        obs, _ = self.env.reset(seed=cfg.seed)
        done_steps, ep_ret, returns, t0 = 0, 0.0, [], time.perf_counter()
        while done_steps < cfg.steps:
            rows: dict[str, list] = {k: [] for k in ("obs", "a", "logp", "v", "r", "d", "cut")}
            boot: dict[int, np.ndarray] = {}
            for t in range(cfg.n_steps):
                with torch.no_grad():
                    log_probs, value = self.net(self.to_tensor(obs))
                a = int(torch.multinomial(log_probs[0].exp(), 1, generator=self._gen))
                nxt, r, term, trunc, _ = self.env.step(a)
                for key, val in zip(rows, (obs, a, float(log_probs[0, a]), float(value[0]),
                                           float(r), bool(term), bool(term or trunc)),
                                    strict=True):
                    rows[key].append(val)
                ep_ret += float(r)
                done_steps += 1
                if trunc and not term:
                    boot[t] = nxt
                if term or trunc:
                    returns.append(ep_ret)
                    ep_ret = 0.0
                    nxt, _ = self.env.reset()
                obs = nxt
            boot[cfg.n_steps - 1] = obs
            rows["cut"][-1] = True
            stats = ppo_update(self.net, self.opt, self._batch(rows, boot), ppo, self._gen)
            stats.update(steps=done_steps, mean_return=float(np.mean(returns[-20:]))
                         if returns else float("nan"), elapsed_s=time.perf_counter() - t0)
            self.history.append(stats)
            if progress:
                progress(stats)
        self.env.close()

    def _batch(self, rows: dict[str, list], boot: dict[int, np.ndarray]) -> Batch:
        ppo = self.cfg.ppo
        values = np.asarray(rows["v"])
        next_values = np.zeros(len(values))
        if boot:
            idx = sorted(boot)
            with torch.no_grad():
                next_values[idx] = self.net(self.to_tensor(np.stack([boot[i] for i in idx])))[1]
        adv, ret = gae(np.asarray(rows["r"]), values, next_values, np.asarray(rows["d"]),
                       np.asarray(rows["cut"]), ppo.gamma, ppo.gae_lambda)
        return Batch(self.to_tensor(np.stack(rows["obs"])), torch.as_tensor(rows["a"]),
                     torch.as_tensor(rows["logp"], dtype=torch.float32),
                     torch.as_tensor(adv, dtype=torch.float32),
                     torch.as_tensor(ret, dtype=torch.float32))

    def evaluate(self, episodes: int, seed: int, env_fn: Callable[[], Any] | None = None,
                 greedy: bool = True) -> tuple[list[float], RoutingMetrics]:
        """Episodes with per-sample inference (only weighted experts run)."""
        env = env_fn() if env_fn else self.env
        weights, episode, returns = [], [], []
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            total, done = 0.0, False
            while not done:
                log_probs, w, _ = self.net.act_one(self.to_tensor(obs))
                a = int(torch.argmax(log_probs)) if greedy else int(
                    torch.multinomial(log_probs.exp(), 1, generator=self._gen))
                obs, r, term, trunc, _ = env.step(a)
                weights.append(w.numpy())
                episode.append(ep)
                total += float(r)
                done = term or trunc
            returns.append(total)
        return returns, soft_metrics(np.stack(weights), episode, self.cfg.top_k)
