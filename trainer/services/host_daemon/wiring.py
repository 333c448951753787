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
``[units.ID]`` tables are the modules' ``unit`` tables with those edges; the config is checked
as ``trainer.library.graph.graph_config.load_config`` checks a file (its schema, then
GraphSpec.validate) — whatever the graph engine refuses is refused here with its message — and
written as ``graph.toml``. The policy units then run in one ``agent``
service (module ``policy-graph``, named after the wiring); every other node is a service of
its own, and the remaining links are the router's routes.

A wiring is a declared interface (docs/host.md, "What a token holder can do"): its keys and
each node's keys are known ones, a node's ``params`` are checked against its module's declared
parameters (``trainer.services.host_daemon.module_packages.check_params``: types, ranges, choices,
paths confined to STATE/deploy or the run directories), and ``max_depth`` is an integer >= 1.
Everything is checked before anything is written; ``graph.toml`` is serialised by
``toml_writer.dumps``, checked from that very text, and only then written (a temporary file renamed
into place), so a refused wiring leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from device.schema import Int
from trainer.services.host_daemon.local_routing import parse_route
from trainer.services.host_daemon.module_packages import (
    NAME_RE,
    ModuleInfo,
    ParamRoots,
    check_params,
)
from trainer.services.host_daemon.toml_writer import dumps

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

GRAPH_MODULE = "policy-graph"
WIRING_KEYS = ("name", "max_depth", "nodes", "links")
NODE_KEYS = ("id", "module", "params")
LINK_KEYS = ("from", "to")
MAX_NODES = 256
MAX_DEPTH = Int(1)
SERVICE_RE = re.compile(r"[a-z][a-z0-9_-]{0,63}")


@dataclass
class Plan:
    """What deploying a wiring starts: services ``(name, module, params)`` and routes."""

    name: str
    services: list[tuple[str, ModuleInfo, dict[str, Any]]] = field(default_factory=list)
    routes: list[tuple[str, str]] = field(default_factory=list)
    graph_toml: Path | None = None
    root: str | None = None


def plan(wiring: dict[str, Any], modules: dict[str, ModuleInfo], out_dir: Path,
         roots: ParamRoots | None = None) -> Plan:
    """Check ``wiring`` and build its Plan (writing ``out_dir/graph.toml`` when it has policy
    units, after every check passed); ValueError with one line naming the node, link,
    parameter or graph key at fault. ``roots`` are the directories path parameters may name
    (none: a path parameter is refused)."""
    if not isinstance(wiring, dict):
        raise ValueError(f"the wiring = {_show(wiring)}: must be a JSON object")
    _known(wiring, WIRING_KEYS, "")
    name = wiring.get("name") or "graph"
    if not (isinstance(name, str) and NAME_RE.fullmatch(name)):
        raise ValueError(f"name = {name!r}: expected 1..64 of a-z 0-9 _ - (starting a-z 0-9)")
    nodes = _nodes(wiring.get("nodes"), modules)
    links = _links(wiring.get("links"), nodes)
    params = {node["id"]: check_params(nodes[node["id"]], node.get("params"), roots,
                                       f"nodes[{i}].params")
              for i, node in enumerate(wiring["nodes"])}
    units = [n for n, m in nodes.items() if m.kind == "policy-unit"]
    result = Plan(name)
    if units:
        if name in nodes:
            raise ValueError(f"name = {name!r}: the graph's service name is also a node id")
        graph_module = modules.get(GRAPH_MODULE)
        if graph_module is None:
            raise ValueError(f"module {GRAPH_MODULE!r} is not in the library")
        result.root = _root(units, nodes, links)
        result.graph_toml = _graph_config(wiring, units, nodes, links, result.root, out_dir)
        # the one path a deploy does not name: the daemon's own, checked graph config
        result.services.append((name, graph_module, {"config": str(result.graph_toml)}))
    for node_id, module in nodes.items():
        if module.kind != "policy-unit":
            result.services.append((node_id, module, params[node_id]))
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


def _show(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _known(raw: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    for key in raw:
        if key not in known:
            raise ValueError(f"{where}{_show(key) if not isinstance(key, str) else key} = "
                             f"{_show(raw[key])}: unknown field; known: {', '.join(known)}")


def check_service_name(name: Any, at: str = "name") -> str:
    """A service name (a node id): 1..64 of a-z 0-9 _ -, starting a-z; it names the
    service's files (``logs/NAME.log``, ``work/NAME/``), so nothing else is taken."""
    if not (isinstance(name, str) and SERVICE_RE.fullmatch(name)):
        raise ValueError(f"{at} = {_show(name)}: expected 1..64 of a-z 0-9 _ - (starting a-z)")
    return name


def _nodes(raw: Any, modules: dict[str, ModuleInfo]) -> dict[str, ModuleInfo]:
    if not isinstance(raw, list) or not raw:
        raise ValueError("nodes: the wiring needs at least one node")
    if len(raw) > MAX_NODES:
        raise ValueError(f"nodes: {len(raw)} nodes; at most {MAX_NODES}")
    nodes: dict[str, ModuleInfo] = {}
    for i, node in enumerate(raw):
        if not isinstance(node, dict):
            raise ValueError(f"nodes[{i}] = {_show(node)}: must be an object with id, module "
                             "and params")
        _known(node, NODE_KEYS, f"nodes[{i}].")
        node_id = check_service_name(node.get("id"), f"nodes[{i}].id")
        if node_id in nodes:
            raise ValueError(f"nodes[{i}].id = {node_id!r}: used twice")
        module_name = node.get("module")
        module = modules.get(module_name) if isinstance(module_name, str) else None
        if module is None:
            raise ValueError(f"nodes[{i}].module = {node.get('module')!r}: not in the module "
                             f"library ({', '.join(sorted(modules))})")
        nodes[node_id] = module
    return nodes


def _links(raw: Any, nodes: dict[str, ModuleInfo]) -> list[tuple[str, str]]:
    if raw is not None and not isinstance(raw, list):
        raise ValueError(f"links = {_show(raw)}: must be a list of {{from, to}} objects")
    links = []
    for i, link in enumerate(raw or []):
        if isinstance(link, dict):
            _known(link, LINK_KEYS, f"links[{i}].")
        src, dst = (link.get("from"), link.get("to")) if isinstance(link, dict) else (None, None)
        if not (isinstance(src, str) and isinstance(dst, str)):
            raise ValueError(f"links[{i}] = {_show(link)}: expected {{\"from\": \"NODE.PORT\", "
                             "\"to\": \"NODE.PORT\"}")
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
    from device.schema import ConfigError, check_file
    from trainer.library.graph.graph_config import GRAPH_SCHEMA, parse_config

    graph: dict[str, Any] = {"root": root}
    if wiring.get("max_depth") not in (None, ""):
        graph["max_depth"] = MAX_DEPTH.check(wiring["max_depth"], (), "max_depth")
    tables: dict[str, Any] = {}
    for unit in units:
        table = dict(nodes[unit].unit or {})
        table["edges"] = [parse_route(d)[0] for s, d in links
                          if parse_route(s) == (unit, "calls")]
        tables[unit] = table
    text = dumps({"graph": graph, "units": tables})
    path = out_dir / "graph.toml"
    # the graph config's own checks (schema, then GraphSpec.validate) on the very text that
    # will be written, relative paths against its directory; nothing is on disk yet
    raw = tomllib.loads(text)
    check_file(GRAPH_SCHEMA.table, raw, path)
    try:
        parse_config(raw, base_dir=out_dir)
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return write_atomic(path, text)


def write_graph_toml(path: Path, raw: dict[str, Any]) -> Path:
    """Write a graph config (``{"graph": {...}, "units": {NAME: {...}}}``) as TOML."""
    return write_atomic(path, dumps({"graph": raw["graph"], "units": raw["units"]}))


def write_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path`` (mode 0600) and rename it into
    place, so ``path`` is never half written and a failed write leaves no file."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path
