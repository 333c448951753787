"""Policy graphs (thesis section 5.3): units, edges, call-and-return, commitment bounds, traces.

- ``graph_spec``: ``GraphSpec``/``UnitSpec`` and validation; ``graph_config``: loading them from
  TOML.
- ``units``: rule-based, SB3 and torch units; ``remote``: units behind the bridge.
- ``engine``: ``PolicyGraph``, the execution engine (stack, bounds, fallback).
- ``call_trace``: JSON-lines call traces, call-sequence printing and timeline plots.
- ``deploy``: run a config locally or split across device and desktop.
"""

from trainer.library.graph.call_trace import TraceWriter, format_trace, plot_timeline, read_trace
from trainer.library.graph.decision import Context, Decision
from trainer.library.graph.engine import EpisodeResult, PolicyGraph
from trainer.library.graph.graph_config import GraphConfig, load_config, parse_config
from trainer.library.graph.graph_errors import DeadlineMissed, GraphRuntimeError
from trainer.library.graph.graph_spec import GraphSpec, UnitSpec
from trainer.library.graph.units import RuleUnit, SB3Unit, TorchUnit, Unit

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
