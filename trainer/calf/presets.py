"""Named network conditions from thesis chapter 8: link presets and training regimes.

Presets (section 8.5.3), each applied independently in both directions of an edge:

- ``ethernet-clean``: delay max(0, N(2, 0.5^2)) ms, no loss, 1 Gbit/s.
- ``wifi-normal``: delay max(0, N(30, 10^2)) ms, 2% Bernoulli loss, 50 Mbit/s.
- ``wifi-degraded``: delay max(0, N(80, 40^2)) ms, 10% Bernoulli loss, 50 Mbit/s (netem on
  top of Wi-Fi-normal, so the same link rate).

Transmit queues hold 1000 packets (the usual interface queue length).

Regimes (sections 8.4.2 and 8.6.2):

- ``baseline``: no network (zero delay, no loss: the shim is then transparent).
- ``delay-only``: fixed 50 ms latency, no jitter, no loss.
- ``full``: the Wi-Fi-normal distribution (mean 30 ms, jitter 10 ms, 2% loss); also ``combined``.
- ``latency-only``: constant 50 ms (the ablation's name for delay-only).
- ``stochastic``: added delay max(0, N(0, 40^2)) ms, no loss.
- ``loss-only``: 10% loss, zero delay.
"""

from __future__ import annotations

from trainer.calf.models import (
    Bandwidth,
    BernoulliLoss,
    ConstantDelay,
    EdgeModel,
    LinkModel,
    NormalDelay,
)

_QUEUE = 1000

LINK_PRESETS: dict[str, LinkModel] = {
    "ethernet-clean": LinkModel(NormalDelay(2.0, 0.5), bandwidth=Bandwidth(1e9, _QUEUE)),
    "wifi-normal": LinkModel(NormalDelay(30.0, 10.0), BernoulliLoss(0.02), Bandwidth(50e6, _QUEUE)),
    "wifi-degraded": LinkModel(
        NormalDelay(80.0, 40.0), BernoulliLoss(0.10), Bandwidth(50e6, _QUEUE)
    ),
}

_FIXED_50 = LinkModel(ConstantDelay(50.0))
REGIME_LINKS: dict[str, LinkModel] = {
    "baseline": LinkModel(),
    "delay-only": _FIXED_50,
    "full": LinkModel(NormalDelay(30.0, 10.0), BernoulliLoss(0.02)),
    "combined": LinkModel(NormalDelay(30.0, 10.0), BernoulliLoss(0.02)),
    "latency-only": _FIXED_50,
    "stochastic": LinkModel(NormalDelay(0.0, 40.0)),
    "loss-only": LinkModel(loss=BernoulliLoss(0.10)),
}


def _normalise(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace(" ", "-").replace("wi-fi", "wifi")


def _lookup(kind: str, table: dict[str, LinkModel], name: str) -> EdgeModel:
    key = _normalise(name)
    if key not in table:
        raise ValueError(f"unknown {kind} {name!r}; known: {', '.join(table)}")
    return EdgeModel.symmetric(table[key])


def preset(name: str) -> EdgeModel:
    """The named link preset in both directions, e.g. ``preset("wifi-degraded")``."""
    return _lookup("preset", LINK_PRESETS, name)


def regime(name: str) -> EdgeModel:
    """The named training/ablation regime in both directions, e.g. ``regime("stochastic")``."""
    return _lookup("regime", REGIME_LINKS, name)
