"""The link library: what a network does to packets, in simulated and in real time.

- ``models``: the toxic interface (``Toxic`` -> ``Stage``) and its delay, loss and bandwidth
  toxics, composed into ``LinkModel`` (one direction) and ``EdgeModel`` (both).
- ``reorder``: ``Reorder``, a toxic that holds packets back so later ones overtake them.
- ``trace``: JSON-lines latency traces and the toxics that replay them.
- ``presets``: the named links (``preset``) and training regimes (``regime``), and the one
  list of each (``PRESETS``, ``REGIMES``).
- ``channel``: per-direction runtime state (packet fate, newest-wins and scheduled delivery).
- ``wallclock``: ``WallClockShim``, an asyncio TCP/UDP forwarder applying an edge in real time.
- ``tracer``: ``LatencyTracer``, per-packet latency from bridge timestamps, as traces.
- ``netns``: ``NetnsLink``, two network namespaces on a veth pair shaped with ``tc tbf``.

The experiments that put these links between environments and policies (the virtual-clock
wrappers, training, evaluation) are in ``trainer.lab.calf``. ``from trainer.library.net import X``
loads only the module that defines ``X``.
"""

import importlib
from typing import Any

# Each public name and the module defining it; importing the package loads none of them, so
# ``trainer.library.net.names`` stays free of numpy for the command line.
_HOME = {
    "models": ("Bandwidth", "BernoulliLoss", "ConstantDelay", "DelayModel", "EdgeModel",
               "GilbertElliott", "LinkModel", "LossModel", "NoLoss", "NormalDelay", "Stage",
               "Toxic", "UniformJitter"),
    "names": ("PRESETS", "REGIMES"),
    "presets": ("LINK_PRESETS", "REGIME_LINKS", "preset", "regime"),
    "reorder": ("Reorder",),
    "trace": ("TraceDelay", "TraceFormatError", "TraceLoss", "TraceRecord", "load_trace",
              "trace_link", "write_trace"),
    "tracer": ("LatencyTracer", "trace_edge"),
    "wallclock": ("WallClockShim",),
}
_MODULE_OF = {name: module for module, names in _HOME.items() for name in names}


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'trainer.library.net' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"trainer.library.net.{module}"), name)
    globals()[name] = value
    return value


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
    "PRESETS",
    "REGIMES",
    "REGIME_LINKS",
    "Reorder",
    "Stage",
    "Toxic",
    "TraceDelay",
    "TraceFormatError",
    "TraceLoss",
    "TraceRecord",
    "UniformJitter",
    "WallClockShim",
    "load_trace",
    "preset",
    "regime",
    "trace_edge",
    "trace_link",
    "write_trace",
]
