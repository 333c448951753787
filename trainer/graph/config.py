"""Policy graphs from TOML.

```toml
[graph]
root = "manager"
max_depth = 2                  # calls below the root

[units.manager]
kind = "rule"                  # rule | sb3 | torch
entry = "trainer.graph.rules:cartpole_manager"
edges = ["stabiliser", "recenter"]

[units.recenter]
kind = "sb3"
path = "recenter.zip"          # relative to the config file
algo = "PPO"
k_min = 1
k_max = 25
placement = "desktop"          # device (default) | desktop
deadline_ms = 100              # a remote unit's answer time before ...
fallback = "stabiliser"        # ... this local unit takes the step

[env]                          # optional: what `pinfactory graph run` steps
id = "CartPole-v1"
control_period_ms = 20         # real-time control period (omit: wait for every decision)
hold = "last"                  # action held while waiting: "last" or an action

[network]                      # optional: the emulated link for split runs
preset = "wifi-normal"
seed = 0
```
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from trainer.graph.spec import GraphSpec, UnitSpec

_UNIT_FIELDS = {"kind", "edges", "k_min", "k_max", "placement", "deadline_ms", "fallback"}
_KINDS = ("rule", "sb3", "torch")


@dataclass
class GraphConfig:
    """A loaded config: the validated graph, its env and network sections, and its folder."""

    spec: GraphSpec
    env: dict[str, Any] = field(default_factory=dict)
    network: dict[str, Any] = field(default_factory=dict)
    base_dir: Path = Path(".")


def load_config(path: str | Path) -> GraphConfig:
    """Read and validate a graph config; ValueError naming the field, unit or edge."""
    path = Path(path)
    with open(path, "rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML ({exc})") from None
    return parse_config(raw, base_dir=path.parent)


def parse_config(raw: dict[str, Any], *, base_dir: str | Path = ".") -> GraphConfig:
    """Build a GraphConfig from already-parsed TOML."""
    graph = raw.get("graph")
    if not isinstance(graph, dict) or "root" not in graph:
        raise ValueError("[graph] root is missing")
    units_raw = raw.get("units")
    if not isinstance(units_raw, dict) or not units_raw:
        raise ValueError("[units] is missing or empty")
    units = {name: _unit(name, body) for name, body in units_raw.items()}
    max_depth = graph.get("max_depth")
    if max_depth is not None and not isinstance(max_depth, int):
        raise ValueError(f"[graph] max_depth={max_depth!r} is not an integer")
    spec = GraphSpec(units, str(graph["root"]), max_depth).validate()
    return GraphConfig(spec, dict(raw.get("env", {})), dict(raw.get("network", {})),
                       Path(base_dir))


def _unit(name: str, body: Any) -> UnitSpec:
    if not isinstance(body, dict):
        raise ValueError(f"[units.{name}] is not a table")
    kind = body.get("kind", "rule")
    if kind not in _KINDS:
        raise ValueError(f"unit {name!r}: kind={kind!r} is not one of {', '.join(_KINDS)}")
    edges = body.get("edges", [])
    if not isinstance(edges, list) or not all(isinstance(e, str) for e in edges):
        raise ValueError(f"unit {name!r}: edges={edges!r} is not a list of unit names")
    for key in ("k_min", "k_max"):
        value = body.get(key)
        if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
            raise ValueError(f"unit {name!r}: {key}={value!r} is not an integer")
    return UnitSpec(
        name=name, kind=kind, edges=tuple(edges), k_min=body.get("k_min", 1),
        k_max=body.get("k_max"), placement=body.get("placement", "device"),
        deadline_ms=body.get("deadline_ms"), fallback=body.get("fallback"),
        options={k: v for k, v in body.items() if k not in _UNIT_FIELDS},
    )
