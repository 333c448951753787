"""Routing metrics (thesis section 5.7.6): usage entropy, switch rate, call durations, forced
returns, and expert/router forward passes per environment step.

A *switch* is a step whose responsible specialist differs from the previous step's within the
same episode (for soft routing: the highest-weight specialist), so the switch rate of fixed
H-step calls is at most 1/H.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass
class RoutingMetrics:
    """Routing behaviour over a set of episodes."""

    usage: list[float]
    usage_entropy: float
    switch_rate: float
    mean_call_duration: float
    call_duration_std: float
    forced_returns_pct: float
    expert_fp_per_step: float
    router_fp_per_step: float
    steps: int

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for JSON)."""
        return asdict(self)


def usage_entropy(usage: Sequence[float] | np.ndarray) -> float:
    """Entropy in nats of a usage distribution (normalised; zeros contribute nothing)."""
    u = np.asarray(usage, dtype=np.float64)
    total = u.sum()
    if total <= 0:
        return 0.0
    p = u[u > 0] / total
    return float(-(p * np.log(p)).sum())


def switch_count(active: Sequence[int] | np.ndarray, episode: Sequence[int] | np.ndarray) -> int:
    """Steps whose specialist differs from the previous step's in the same episode."""
    a, e = np.asarray(active), np.asarray(episode)
    if a.size < 2:
        return 0
    return int(np.sum((a[1:] != a[:-1]) & (e[1:] == e[:-1])))


def hard_metrics(active: Sequence[int], episode: Sequence[int], calls: Sequence[tuple[int, bool]],
                 k: int) -> RoutingMetrics:
    """Metrics of hard routing: one specialist index per step, and per call (duration, forced).

    One expert forward per step; one router forward per call.
    """
    a = np.asarray(active, dtype=np.int64)
    steps = int(a.size)
    usage = np.bincount(a, minlength=k) / max(1, steps)
    durations = np.asarray([d for d, _ in calls], dtype=np.float64)
    forced = sum(1 for _, f in calls if f)
    return RoutingMetrics(
        usage=usage.tolist(), usage_entropy=usage_entropy(usage),
        switch_rate=switch_count(a, episode) / max(1, steps),
        mean_call_duration=float(durations.mean()) if durations.size else 0.0,
        call_duration_std=float(durations.std()) if durations.size else 0.0,
        forced_returns_pct=100.0 * forced / max(1, len(calls)),
        expert_fp_per_step=1.0 if steps else 0.0,
        router_fp_per_step=len(calls) / max(1, steps), steps=steps,
    )


def soft_metrics(weights: np.ndarray, episode: Sequence[int], top_k: int | None = None
                 ) -> RoutingMetrics:
    """Metrics of soft routing from per-step mixture weights (steps, K).

    Every step runs the router once and ``top_k`` experts (all K when ``top_k`` is None); there
    are no calls, so durations and forced returns are zero.
    """
    w = np.asarray(weights, dtype=np.float64)
    steps, k = w.shape
    usage = w.mean(axis=0) if steps else np.zeros(k)
    return RoutingMetrics(
        usage=usage.tolist(), usage_entropy=usage_entropy(usage),
        switch_rate=switch_count(w.argmax(axis=1), episode) / max(1, steps),
        mean_call_duration=0.0, call_duration_std=0.0, forced_returns_pct=0.0,
        expert_fp_per_step=float(top_k or k) if steps else 0.0,
        router_fp_per_step=1.0 if steps else 0.0, steps=steps,
    )


def metrics_from_trace(events: list[dict[str, Any]], experts: Sequence[str]) -> RoutingMetrics:
    """Hard-routing metrics from an engine call trace (``act`` and call/return events)."""
    from trainer.library.graph.call_trace import invocations

    index = {name: i for i, name in enumerate(experts)}
    acts = [ev for ev in events if ev["event"] == "act" and ev.get("by", ev["unit"]) in index]
    active = [index[ev.get("by", ev["unit"])] for ev in acts]
    episode = [ev["episode"] for ev in acts]
    calls = [(inv.end - inv.start, inv.ended == "forced_return")
             for invs in invocations(events).values() for inv in invs
             if inv.unit in index and inv.end is not None]
    return hard_metrics(active, episode, calls, len(experts))
