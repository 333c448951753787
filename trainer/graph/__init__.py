"""Policy graphs (thesis section 5.3): units, edges, call-and-return, commitment bounds, traces.

- ``spec``: ``GraphSpec``/``UnitSpec`` and validation; ``config``: loading them from TOML.
- ``units``: rule-based, SB3 and torch units; ``remote``: units behind the bridge.
- ``engine``: ``PolicyGraph``, the execution engine (stack, bounds, fallback).
- ``trace``: JSON-lines call traces, call-sequence printing and timeline plots.
- ``deploy``: run a config locally or split across device and desktop.
"""

from trainer.graph.config import GraphConfig, load_config, parse_config
from trainer.graph.decision import Context, Decision
from trainer.graph.engine import EpisodeResult, PolicyGraph
from trainer.graph.errors import DeadlineMissed, GraphRuntimeError
from trainer.graph.spec import GraphSpec, UnitSpec
from trainer.graph.trace import TraceWriter, format_trace, plot_timeline, read_trace
from trainer.graph.units import RuleUnit, SB3Unit, TorchUnit, Unit

__all__ = [
    "Context",
    "DeadlineMissed",
    "Decision",
    "EpisodeResult",
    "GraphConfig",
    "GraphRuntimeError",
    "GraphSpec",
    "PolicyGraph",
    "RuleUnit",
    "SB3Unit",
    "TorchUnit",
    "TraceWriter",
    "Unit",
    "UnitSpec",
    "format_trace",
    "load_config",
    "parse_config",
    "plot_timeline",
    "read_trace",
]
