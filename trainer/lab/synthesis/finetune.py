"""Fine-tuning the synthesised graph with PPO through the graph engine.

The graph is the hard-routing template of ``trainer.library.routing.hard`` (a router over K
specialists, each call committed for exactly H steps, so the engine's commitment bounds and call
traces apply), started from the pretrained units. Each rollout's update is PPO for every specialist
and the router, with a small load-balancing penalty on the router (the Switch-Transformer
auxiliary loss K * sum_k f_k P_k, f_k the share of argmax choices and P_k the mean
probability), followed by an auxiliary imitation step per specialist: ``imitation`` times
KL(pi_T || pi_k) on the observations it acted on in that rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from trainer.lab.synthesis.teacher import Teacher
from trainer.lab.synthesis.unit_pretraining import kl_teacher_student
from trainer.library.routing.hard import HardConfig, HardRouting
from trainer.library.routing.nets import GridActorCritic
from trainer.library.routing.routing_metrics import metrics_from_trace


@dataclass(frozen=True)
class LoadBalance:
    """coef * K * sum_k f_k P_k on a batch of router probabilities (B, K); 1 * coef if uniform."""

    coef: float = 0.01

    def __call__(self, probs: torch.Tensor) -> torch.Tensor:
        k = probs.shape[-1]
        f = torch.bincount(probs.argmax(-1), minlength=k).float() / probs.shape[0]
        return self.coef * k * (f * probs.mean(0)).sum()


class SynthRouting(HardRouting):
    """HardRouting over given (pretrained) networks, with the teacher's imitation term."""

    def __init__(self, env_fn: Callable[[], Any], cfg: HardConfig, router: GridActorCritic,
                 experts: list[GridActorCritic], teacher: Teacher, imitation: float = 0.1,
                 minibatch: int = 64) -> None:
        if len(experts) != cfg.k:
            raise ValueError(f"experts: {len(experts)} networks for k={cfg.k}")
        super().__init__(env_fn, cfg)
        self.teacher = teacher
        self.imitation = imitation
        self.minibatch = minibatch
        self.router_net = router
        self.router.sampler.net = router
        self.expert_nets = list(experts)
        for name, net in zip(self.names, self.expert_nets, strict=True):
            self.experts[name].sampler.net = net
        opt = dict(lr=cfg.ppo.lr, eps=cfg.ppo.eps)
        self.router_opt = torch.optim.Adam(router.parameters(), **opt)
        self.expert_opts = [torch.optim.Adam(n.parameters(), **opt) for n in self.expert_nets]

    def _update(self) -> dict[str, float]:
        stats = super()._update()
        if self.imitation > 0:
            kls = [self._imitate(self.experts[n].buffer.obs, net, opt) for n, net, opt in
                   zip(self.names, self.expert_nets, self.expert_opts, strict=True)]
            stats["imitation_kl"] = float(np.nanmean(kls)) if any(k == k for k in kls) \
                else float("nan")
        return stats

    def _imitate(self, obs: list[np.ndarray], net: GridActorCritic,
                 opt: torch.optim.Optimizer) -> float:
        if not obs:
            return float("nan")
        raw = np.stack(obs)
        with torch.no_grad():
            target = self.teacher.log_probs(torch.as_tensor(raw, dtype=torch.float32))
        x = self.to_tensor(raw)
        order = torch.randperm(len(raw), generator=self._gen)
        total, n = 0.0, 0
        for start in range(0, len(raw), self.minibatch):
            idx = order[start:start + self.minibatch]
            kl = kl_teacher_student(target[idx], net(x[idx])[0]).mean()
            opt.zero_grad()
            (self.imitation * kl).backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), self.cfg.ppo.max_grad_norm)
            opt.step()
            total, n = total + float(kl.detach()), n + 1
        return total / n


def collapse(events: list[dict[str, Any]], names: list[str], share: float = 0.95) -> float:
    """Fraction of episodes in which one specialist made more than ``share`` of the actions."""
    per: dict[int, dict[str, int]] = {}
    for ev in events:
        who = ev.get("by", ev.get("unit"))
        if ev["event"] == "act" and who in names:
            counts = per.setdefault(ev["episode"], {})
            counts[who] = counts.get(who, 0) + 1
    if not per:
        return 0.0
    hits = [max(c.values()) > share * sum(c.values()) for c in per.values()]
    return float(np.mean(hits))


def graph_metrics(returns: list[float], events: list[dict[str, Any]],
                  names: list[str]) -> dict[str, Any]:
    """Return, success (a MiniGrid episode succeeds when its return is positive), routing
    entropy (nats), collapse, switch rate and mean call duration."""
    m = metrics_from_trace(events, names)
    r = np.asarray(returns, dtype=np.float64)
    return {"episodes": int(r.size), "return": float(r.mean()), "return_std": float(r.std()),
            "success_pct": 100.0 * float((r > 0).mean()), "entropy": m.usage_entropy,
            "collapse": collapse(events, names), "usage": m.usage,
            "switch_rate": m.switch_rate, "mean_call": m.mean_call_duration}
