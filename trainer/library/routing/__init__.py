"""Routers over specialist units (thesis section 5.7) and the policy-graph training template.

- ``hard``: hard routing (sample one of K specialists, commit for H steps) run by the graph
  engine, trained with unit-local step buffers and call-level router transitions.
- ``soft``: soft mixture-of-experts and soft top-k comparators.
- ``penalty``: the usage-threshold anti-collapse penalty and the switching penalty.
- ``routing_metrics``: usage entropy, switch rate, call durations, forced returns, forward passes.
- ``smdp``: ``RouterEnv``, the router over frozen units as a Gymnasium semi-MDP.
- ``ppo``, ``buffers``, ``nets``: the PPO update, buffers and small networks they share.
"""

from trainer.library.routing.penalty import UsagePenalty, switching_penalty
from trainer.library.routing.routing_metrics import (
    RoutingMetrics,
    hard_metrics,
    metrics_from_trace,
    soft_metrics,
    usage_entropy,
)
from trainer.library.routing.smdp import RouterEnv

__all__ = [
    "RouterEnv",
    "RoutingMetrics",
    "UsagePenalty",
    "hard_metrics",
    "metrics_from_trace",
    "soft_metrics",
    "switching_penalty",
    "usage_entropy",
]
