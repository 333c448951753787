"""A graph wired from module instances -> a graph config (checked by its own loader) and the
services and routes that run it.

A wiring is JSON (what the console's graph page sends)::

    {"name": "cartpole-graph", "max_depth": 1,
     "nodes": [{"id": "env", "module": "cartpole"},
               {"id": "manager", "module": "manager"},
               {"id": "stabiliser", "module": "stabiliser"}],
     "links": [{"from": "env.observation", "to": "manager.observation"},
               {"from": "manager.action", "to": "env.action"},
               {"from": "manager.calls", "to": "stabiliser.called"}]}

Every ``from`` must be an output and every ``to`` an input of its node's module. Policy-unit
nodes form one policy graph: a ``calls -> called`` link is a graph edge, the unit that gets
the observation (from an environment, directly or through a shim) is the root. Their
``[units.ID]`` tables are the modules' ``unit`` tables with those edges; the config is written
as ``graph.toml`` and read back by ``trainer.graph.config.load_config`` — whatever the graph
engine refuses is refused here with its message. The policy units then run in one ``agent``
service (module ``policy-graph``, named after the wiring); every other node is a service of
its own, and the remaining links are the router's routes.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.host.manifest import NAME_RE, ModuleInfo
from trainer.host.routing import parse_route

GRAPH_MODULE = "policy-graph"


@dataclass
class Plan:
    """What deploying a wiring starts: services ``(name, module, params)`` and routes."""

    name: str
    services: list[tuple[str, ModuleInfo, dict[str, Any]]] = field(default_factory=list)
    routes: list[tuple[str, str]] = field(default_factory=list)
    graph_toml: Path | None = None
    root: str | None = None


def plan(wiring: dict[str, Any], modules: dict[str, ModuleInfo], out_dir: Path) -> Plan:
    """Check ``wiring`` and build its Plan (writing ``out_dir/graph.toml`` when it has policy
    units); ValueError with one line naming the node, link or graph key at fault."""
    name = wiring.get("name") or "graph"
    if not (isinstance(name, str) and NAME_RE.fullmatch(name)):
        raise ValueError(f"name = {name!r}: expected 1..64 of a-z 0-9 _ - (starting a-z 0-9)")
    nodes = _nodes(wiring.get("nodes"), modules)
    links = _links(wiring.get("links"), nodes)
    units = [n for n, m in nodes.items() if m.kind == "policy-unit"]
    result = Plan(name)
    if units:
        if name in nodes:
            raise ValueError(f"name = {name!r}: the graph's service name is also a node id")
        result.root = _root(units, nodes, links)
        result.graph_toml = _graph_config(wiring, units, nodes, links, result.root, out_dir)
        graph_module = modules.get(GRAPH_MODULE)
        if graph_module is None:
            raise ValueError(f"module {GRAPH_MODULE!r} is not in the library")
        result.services.append((name, graph_module, {"config": str(result.graph_toml)}))
    for node_id, module in nodes.items():
        if module.kind != "policy-unit":
            params = next(n.get("params") or {} for n in wiring["nodes"] if n["id"] == node_id)
            result.services.append((node_id, module, dict(params)))
    for src, dst in links:
        s, d = parse_route(src), parse_route(dst)
        if s[1] == "calls":
            continue
        # the root's observation and action are the graph service's; other units' are unused
        if s[0] in units:
            if s[0] != result.root:
                continue
            src = f"{name}.{s[1]}"
        if d[0] in units:
            if d[0] != result.root:
                continue
            dst = f"{name}.{d[1]}"
        result.routes.append((src, dst))
    return result


def _nodes(raw: Any, modules: dict[str, ModuleInfo]) -> dict[str, ModuleInfo]:
    if not isinstance(raw, list) or not raw:
        raise ValueError("nodes: the wiring needs at least one node")
    nodes: dict[str, ModuleInfo] = {}
    for i, node in enumerate(raw):
        node_id = node.get("id") if isinstance(node, dict) else None
        if not (isinstance(node_id, str) and re.fullmatch(r"[a-z][a-z0-9_-]{0,63}", node_id)):
            raise ValueError(f"nodes[{i}].id = {node_id!r}: expected 1..64 of a-z 0-9 _ - "
                             "(starting a-z)")
        if node_id in nodes:
            raise ValueError(f"nodes[{i}].id = {node_id!r}: used twice")
        module = modules.get(node.get("module"))
        if module is None:
            raise ValueError(f"nodes[{i}].module = {node.get('module')!r}: not in the module "
                             f"library ({', '.join(sorted(modules))})")
        if node.get("params") is not None and not isinstance(node["params"], dict):
            raise ValueError(f"nodes[{i}].params: must be an object")
        nodes[node_id] = module
    return nodes


def _links(raw: Any, nodes: dict[str, ModuleInfo]) -> list[tuple[str, str]]:
    links = []
    for i, link in enumerate(raw or []):
        src, dst = (link.get("from"), link.get("to")) if isinstance(link, dict) else (None, None)
        for key, end, ports in (("from", src, "outputs"), ("to", dst, "inputs")):
            node, port = parse_route(str(end))
            if node not in nodes:
                raise ValueError(f"links[{i}].{key} = {end!r}: no node {node!r}")
            if port not in getattr(nodes[node], ports):
                raise ValueError(f"links[{i}].{key} = {end!r}: module {nodes[node].name!r} "
                                 f"has {ports} {', '.join(getattr(nodes[node], ports)) or 'none'}")
        if (parse_route(src)[1] == "calls") != (parse_route(dst)[1] == "called"):
            raise ValueError(f"links[{i}]: {src} -> {dst}: 'calls' links go to 'called' "
                             "inputs only")
        links.append((src, dst))
    return links


def _root(units: list[str], nodes: dict[str, ModuleInfo], links: list[tuple[str, str]]) -> str:
    feeds = {parse_route(d)[0] for s, d in links
             if parse_route(d)[1] == "observation" and parse_route(s)[0] not in units}
    roots = [u for u in units if u in feeds]
    if len(roots) != 1:
        raise ValueError(
            "the policy graph needs exactly one root: the unit whose observation comes from "
            f"an environment (or shim); found {', '.join(roots) or 'none'}")
    return roots[0]


def _graph_config(wiring: dict[str, Any], units: list[str], nodes: dict[str, ModuleInfo],
                  links: list[tuple[str, str]], root: str, out_dir: Path) -> Path:
    from trainer.graph.config import load_config

    graph: dict[str, Any] = {"root": root}
    if wiring.get("max_depth") not in (None, ""):
        graph["max_depth"] = wiring["max_depth"]
    tables: dict[str, Any] = {}
    for unit in units:
        table = dict(nodes[unit].unit or {})
        table["edges"] = [parse_route(d)[0] for s, d in links
                          if parse_route(s) == (unit, "calls")]
        tables[unit] = table
    path = write_graph_toml(out_dir / "graph.toml", {"graph": graph, "units": tables})
    load_config(path)  # the graph config's own checks: schema, then GraphSpec.validate
    return path


def write_graph_toml(path: Path, raw: dict[str, Any]) -> Path:
    """Write a graph config (``{"graph": {...}, "units": {NAME: {...}}}``) as TOML."""
    lines = ["[graph]", *(f"{k} = {_toml(v)}" for k, v in raw["graph"].items())]
    for unit, table in raw["units"].items():
        lines += ["", f"[units.{unit}]", *(f"{k} = {_toml(v)}" for k, v in table.items())]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)  # strings, numbers, booleans are TOML as JSON writes them
