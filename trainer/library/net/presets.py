"""Named network conditions from thesis chapter 8: link presets and training regimes.

Every figure below describes the **round trip** of one decision: the observation's uplink
plus the action's downlink, i.e. the end-to-end latency and loss the control loop observes
(thesis section 8.5.3: "Observed latency: mean 80 ms, jitter 40 ms, loss 10%"; its deployment
latency table reports Wi-Fi-degraded at 82 ms median). ``EdgeModel.round_trip`` splits a
round trip into two independent, identical directions:

- delay per direction max(0, N(mean / 2, (std / sqrt 2)^2)) ms, so the two unclipped delays
  sum to mean ``mean`` and standard deviation ``std`` (a constant ``mean / 2`` when std is 0);
- Bernoulli loss per direction p_dir = 1 - sqrt(1 - p), so a decision loses its observation or
  its action with probability ``p``.

Presets (section 8.5.3), round trip:

- ``ethernet-clean``: 2 +- 0.5 ms, no loss (per direction N(1, 0.354^2) ms); 1 Gbit/s.
- ``wifi-normal``: 30 +- 10 ms, 2% loss (per direction N(15, 7.07^2) ms, 1.01%); 50 Mbit/s.
- ``wifi-degraded``: 80 +- 40 ms, 10% loss (per direction N(40, 28.3^2) ms, 5.13%); 50 Mbit/s
  (netem on top of Wi-Fi-normal, so the same link rate).

Link rates and transmit queues (1000 packets, the usual interface queue length) apply to each
direction.

Regimes (sections 8.4.2 and 8.6.2), also round trip: the ablation (lines "latency-only
(constant 50 ms), stochastic additional delay max(0, N(0, 40^2)) ms, loss-only (10% dropout,
zero delay)") names the condition the policy trains under and is evaluated against
Wi-Fi-degraded's observed 80 +- 40 ms, 10%, so its figures are read the same way, end to end:

- ``baseline``: no network (zero delay, no loss: the shim is then transparent).
- ``delay-only``: fixed 50 ms round trip (25 ms each way), no jitter, no loss.
- ``full``: the Wi-Fi-normal figures (30 +- 10 ms, 2%); ``combined`` is another name for it.
  (Training under ``full`` uses a mixture of the presets instead, see
  ``trainer.lab.calf.calf_training``.)
- ``latency-only``: constant 50 ms (the ablation's name for delay-only).
- ``stochastic``: added delay max(0, N(0, 40^2)) ms round trip: max(0, N(0, 28.3^2)) each way.
- ``loss-only``: 10% of decisions lost (5.13% each way), zero delay.

The names, in order, are ``trainer.library.net.names.PRESETS`` and ``REGIMES``, the one list of each
(training, the command line and the benches read them).
"""

from __future__ import annotations

from trainer.library.net.models import Bandwidth, EdgeModel
from trainer.library.net.names import PRESETS, REGIMES

_QUEUE = 1000

LINK_PRESETS: dict[str, EdgeModel] = dict(zip(PRESETS, (
    EdgeModel.round_trip(2.0, 0.5, bandwidth=Bandwidth(1e9, _QUEUE)),  # ethernet-clean
    EdgeModel.round_trip(30.0, 10.0, 0.02, Bandwidth(50e6, _QUEUE)),  # wifi-normal
    EdgeModel.round_trip(80.0, 40.0, 0.10, Bandwidth(50e6, _QUEUE)),  # wifi-degraded
), strict=True))

_FIXED_50 = EdgeModel.round_trip(50.0)
REGIME_LINKS: dict[str, EdgeModel] = dict(zip(REGIMES, (
    EdgeModel(),  # baseline
    _FIXED_50,  # delay-only
    EdgeModel.round_trip(30.0, 10.0, 0.02),  # full
    _FIXED_50,  # latency-only
    EdgeModel.round_trip(0.0, 40.0),  # stochastic
    EdgeModel.round_trip(0.0, 0.0, 0.10),  # loss-only
), strict=True))
_ALIASES = {"combined": "full"}

__all__ = ["LINK_PRESETS", "PRESETS", "REGIMES", "REGIME_LINKS", "preset", "regime"]


def _normalise(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace(" ", "-").replace("wi-fi", "wifi")


def _lookup(kind: str, table: dict[str, EdgeModel], name: str) -> EdgeModel:
    key = _normalise(name)
    key = _ALIASES.get(key, key)
    if key not in table:
        raise ValueError(f"unknown {kind} {name!r}; known: {', '.join(table)}")
    return table[key]


def preset(name: str) -> EdgeModel:
    """The named link preset (round-trip figures, split over both directions)."""
    return _lookup("preset", LINK_PRESETS, name)


def regime(name: str) -> EdgeModel:
    """The named training/ablation regime (round-trip figures), e.g. ``regime("stochastic")``."""
    return _lookup("regime", REGIME_LINKS, name)
