"""Policy graphs from TOML.

```toml
[graph]
root = "manager"
max_depth = 2                  # calls below the root

[units.manager]                # one table per unit; every key: docs/config.md
kind = "rule"                  # rule | sb3 | torch
entry = "trainer.library.graph.rules:cartpole_manager"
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

from device.schema import (
    AnyTable,
    Bool,
    ConfigError,
    Either,
    Float,
    Int,
    Key,
    List,
    Schema,
    Str,
    Table,
    Tables,
    check_file,
    read_toml,
)
from trainer.library.graph.graph_spec import PLACEMENTS, GraphSpec, UnitSpec
from trainer.library.net.names import PRESETS

_UNIT_FIELDS = ("kind", "edges", "k_min", "k_max", "placement", "deadline_ms", "fallback")
_NAME = Str(min_len=1)
_ENTRY = Str(pattern=r"[\w.]+:[\w.]+", hint="an entry 'package.module:attribute'")

UNIT_TABLE = Table((
    Key("kind", Str(("rule", "sb3", "torch")), "rule",
        "rule: a Python callable; sb3: a saved SB3 model; torch: a torch module"),
    Key("edges", List(_NAME), [], "units this unit may call"),
    Key("k_min", Int(0), 1, "least environment actions per call"),
    Key("k_max", Int(1), None, "most environment actions per call; unset: unbounded"),
    Key("placement", Str(PLACEMENTS), "device", "where the unit runs in split mode"),
    Key("deadline_ms", Float(0, lo_open=True), None,
        "a remote unit's answer time before `fallback` takes the step"),
    Key("fallback", _NAME, None, "local unit that acts when the deadline is missed"),
    Key("entry", _ENTRY, None, "rule: fn(obs, ctx) or a factory of one; torch: module factory"),
    Key("params", AnyTable(), None, "keyword arguments for the entry's factory"),
    Key("path", Str(min_len=1), None, "sb3: the saved model, relative to the config file"),
    Key("algo", Str(min_len=1), "PPO", "sb3: the algorithm class (SB3 or sb3-contrib)"),
    Key("weights", Str(min_len=1), None, "torch: a safetensors file, relative to the config; "
                                         "rule: the same, passed to the factory as `weights`"),
    Key("deterministic", Bool(), True, "sb3, torch: act on the most likely action"),
    Key("termination", _ENTRY, None, "beta(obs) -> float: the unit's learned termination"),
), "One unit; NAME is the unit's name, used by `root`, `edges` and `fallback`.")

GRAPH_SCHEMA = Schema(
    "graph",
    Table((
        Key("graph", Table((
            Key("root", _NAME, doc="the unit called first at every step"),
            Key("max_depth", Int(1), None, "calls below the root; needed when units form a "
                                           "cycle"),
        ), "The graph's root and depth bound.")),
        Key("units", Tables(UNIT_TABLE)),
        Key("env", Table((
            Key("id", Str(min_len=1), None, "Gymnasium id that `pinfactory graph run` steps "
                "(or a task's short name: cartpole, minigrid-doorkey, ...)"),
            Key("control_period_ms", Float(0, lo_open=True), None,
                "real-time control period; unset: wait for every decision"),
            Key("hold", Either((Str(("last",)), Int(0), List(Float()))), "last",
                "action held while waiting: \"last\" or an action"),
            Key("image_only", Bool(), False, "observe only the image of a MiniGrid env"),
        ), "What `pinfactory graph run` steps (optional)."), None),
        Key("network", Table((
            Key("preset", Str(PRESETS), "wifi-normal", "the emulated link of split runs"),
            Key("seed", Int(0), None, "the link's seed; unset: the run's seed"),
        ), "The emulated link for split runs (optional)."), None),
    )),
    "A policy graph (`pinfactory graph run FILE`, `pinfactory serve FILE --handler graph`)."
)


@dataclass
class GraphConfig:
    """A loaded config: the validated graph, its env and network sections, and its folder."""

    spec: GraphSpec
    env: dict[str, Any] = field(default_factory=dict)
    network: dict[str, Any] = field(default_factory=dict)
    base_dir: Path = Path(".")


def load_config(path: str | Path) -> GraphConfig:
    """Read and validate a graph config; ConfigError naming the file and the table.key."""
    path = Path(path)
    raw = read_toml(path)
    check_file(GRAPH_SCHEMA.table, raw, path)
    try:
        return parse_config(raw, base_dir=path.parent)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def parse_config(raw: dict[str, Any], *, base_dir: str | Path = ".") -> GraphConfig:
    """Build a GraphConfig from already-parsed TOML (checked against GRAPH_SCHEMA)."""
    values = GRAPH_SCHEMA.table.check(raw)
    if not values["units"]:
        raise ConfigError("[units] is empty; declare at least one [units.NAME]")
    graph = values["graph"]
    units = {name: _unit(name, body, raw["units"][name]) for name, body in values["units"].items()}
    spec = GraphSpec(units, graph["root"], graph["max_depth"]).validate()
    # env and network keep only the keys given, so callers' own fallbacks still apply
    return GraphConfig(spec, _given(values["env"], raw.get("env")),
                       _given(values["network"], raw.get("network")), Path(base_dir))


def _given(values: dict[str, Any] | None, raw: dict[str, Any] | None) -> dict[str, Any]:
    return {k: values[k] for k in raw or {}} if values else {}


def _unit(name: str, body: dict[str, Any], raw: dict[str, Any]) -> UnitSpec:
    return UnitSpec(
        name=name, **{k: body[k] for k in _UNIT_FIELDS if k != "edges"},
        edges=tuple(body["edges"]),
        options={k: body[k] for k in raw if k not in _UNIT_FIELDS},
    )
