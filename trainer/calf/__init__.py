"""CALF: network models and shims that put latency, jitter, loss and bandwidth on graph edges.

- ``models``: delay, loss and bandwidth models composed into ``LinkModel`` and ``EdgeModel``.
- ``trace``: JSON-lines latency traces and the models that replay them.
- ``presets``: the thesis's named links (``preset``) and training regimes (``regime``).
- ``channel``: per-direction runtime state (packet fate, newest-wins delivery).
- ``virtual_clock``: ``VirtualClockShim``, a Gymnasium wrapper in simulated time.
- ``wallclock``: ``WallClockShim``, an asyncio TCP/UDP forwarder in real time.
- ``tracer``: ``LatencyTracer``, per-packet latency from bridge timestamps, as traces.
- ``wire``: environment state vectors carried losslessly in bridge DATA packets.
- ``envs``, ``training``: the experiments' environments and network-aware training regimes.
- ``policy``, ``realtime``, ``policy_server``: a trained policy served over the bridge, once a
  control period, and the real-time environment loop behind a wall-clock shim.
- ``evaluate``, ``report``: deployment modes, per-seed statistics, tables and plots.
"""

from trainer.calf.models import (
    Bandwidth,
    BernoulliLoss,
    ConstantDelay,
    DelayModel,
    EdgeModel,
    GilbertElliott,
    LinkModel,
    LossModel,
    NoLoss,
    NormalDelay,
    UniformJitter,
)
from trainer.calf.presets import LINK_PRESETS, REGIME_LINKS, preset, regime
from trainer.calf.trace import (
    TraceDelay,
    TraceFormatError,
    TraceLoss,
    TraceRecord,
    load_trace,
    trace_link,
    write_trace,
)
from trainer.calf.tracer import LatencyTracer, trace_edge
from trainer.calf.virtual_clock import VirtualClockShim
from trainer.calf.wallclock import WallClockShim

__all__ = [
    "Bandwidth",
    "BernoulliLoss",
    "ConstantDelay",
    "DelayModel",
    "EdgeModel",
    "GilbertElliott",
    "LINK_PRESETS",
    "LatencyTracer",
    "LinkModel",
    "LossModel",
    "NoLoss",
    "NormalDelay",
    "REGIME_LINKS",
    "TraceDelay",
    "TraceFormatError",
    "TraceLoss",
    "TraceRecord",
    "UniformJitter",
    "VirtualClockShim",
    "WallClockShim",
    "load_trace",
    "preset",
    "regime",
    "trace_edge",
    "trace_link",
    "write_trace",
]
