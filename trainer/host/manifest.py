"""Module packages: a directory with an ``info.json`` manifest, and the module library.

```json
{
  "name": "cartpole",
  "version": "1.0.0",
  "kind": "environment",
  "description": "CartPole-v1 stepped on the actions it receives",
  "entry": "service:run",
  "inputs": ["action"],
  "outputs": ["observation"],
  "resources": {"cpu": 0.5, "memory_mb": 300},
  "params": {"env_id": "CartPole-v1", "seed": 0}
}
```

``entry`` is ``module:function``; the package directory comes first on the service's
``sys.path``, so ``service:run`` is ``service.py`` beside ``info.json``. A ``policy-unit``
module also has ``unit``: one ``[units.NAME]`` table of a graph config (docs/config.md).

``load_info`` checks every field and reports every mistake, one line each
(``PATH: field = value: limit``), in one ``ManifestError``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

KINDS = ("environment", "agent", "shim", "logger", "policy-unit")
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
PORT_RE = re.compile(r"[a-z][a-z0-9_]{0,31}")
ENTRY_RE = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")
VERSION_RE = re.compile(r"\d+(\.\d+){0,2}")
MAX_PORTS = 16
RESOURCE_LIMITS = {"cpu": (0.0, 64.0), "memory_mb": (1, 1_048_576)}
KNOWN = ("name", "version", "kind", "description", "entry", "inputs", "outputs", "resources",
         "params", "unit")
LIBRARY = Path(__file__).parent / "modules"
"""The module library shipped with the project."""


class ManifestError(ValueError):
    """An ``info.json`` that does not match the format; ``errors`` has one line per mistake."""

    def __init__(self, errors: list[str]) -> None:
        self.errors = errors
        super().__init__(errors[0] if len(errors) == 1 else
                         f"{errors[0]} (and {len(errors) - 1} more: {'; '.join(errors[1:])})")


@dataclass(frozen=True)
class ModuleInfo:
    """A checked manifest and the directory it came from."""

    name: str
    kind: str
    entry: str
    path: Path
    version: str = "0"
    description: str = ""
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    resources: dict[str, float] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    unit: dict[str, Any] | None = None

    def as_json(self) -> dict[str, Any]:
        """The manifest as the console and ``host status`` show it."""
        return {"name": self.name, "kind": self.kind, "version": self.version,
                "description": self.description, "entry": self.entry,
                "inputs": list(self.inputs), "outputs": list(self.outputs),
                "resources": self.resources, "params": self.params, "unit": self.unit,
                "path": str(self.path)}


def load_info(directory: str | Path) -> ModuleInfo:
    """Read and check ``DIRECTORY/info.json``; ManifestError listing every mistake."""
    directory = Path(directory)
    path = directory / "info.json"
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError([f"{path}: no such file (a module package needs info.json)"]) \
            from None
    except json.JSONDecodeError as exc:
        raise ManifestError([f"{path}: not JSON: {exc.msg} at line {exc.lineno} column "
                             f"{exc.colno}"]) from None
    return check_info(raw, directory, str(path))


def check_info(raw: Any, directory: Path, where: str = "info.json") -> ModuleInfo:
    """Check a parsed manifest; ManifestError with one line per mistake."""
    if not isinstance(raw, dict):
        raise ManifestError([f"{where}: expected a JSON object, got {type(raw).__name__}"])
    errors: list[str] = []

    def bad(key: str, value: Any, limit: str) -> None:
        errors.append(f"{where}: {key} = {json.dumps(value)}: {limit}")

    for key in raw:
        if key not in KNOWN:
            bad(key, raw[key], f"unknown field; known: {', '.join(KNOWN)}")
    for key in ("name", "kind", "entry"):
        if key not in raw:
            errors.append(f"{where}: {key}: missing (required)")
    _match(raw, "name", NAME_RE, "a name of 1..64 of a-z 0-9 _ - (starting a-z 0-9)", bad)
    _match(raw, "entry", ENTRY_RE, "an entry 'module:function'", bad)
    _match(raw, "version", VERSION_RE, "a version like 1, 1.2 or 1.2.3", bad)
    if "kind" in raw and raw["kind"] not in KINDS:
        bad("kind", raw["kind"], f"must be one of {', '.join(KINDS)}")
    if "description" in raw and not isinstance(raw["description"], str):
        bad("description", raw["description"], "must be a string")
    for key in ("inputs", "outputs"):
        _ports(raw, key, bad)
    _resources(raw.get("resources", {}), bad)
    for key in ("params", "unit"):
        if key in raw and not isinstance(raw[key], dict):
            bad(key, raw[key], "must be a JSON object")
    if raw.get("kind") == "policy-unit" and "unit" not in raw:
        errors.append(f"{where}: unit: missing (a policy-unit module needs its graph unit "
                      "table)")
    elif raw.get("kind") != "policy-unit" and "unit" in raw:
        bad("unit", raw["unit"], "only a policy-unit module has a unit table")
    if errors:
        raise ManifestError(errors)
    return ModuleInfo(name=raw["name"], kind=raw["kind"], entry=raw["entry"], path=directory,
                      version=str(raw.get("version", "0")),
                      description=raw.get("description", ""),
                      inputs=tuple(raw.get("inputs", ())), outputs=tuple(raw.get("outputs", ())),
                      resources=dict(raw.get("resources", {})), params=dict(raw.get("params", {})),
                      unit=raw.get("unit"))


def _match(raw: dict, key: str, pattern: re.Pattern, limit: str, bad) -> None:
    if key in raw and not (isinstance(raw[key], str) and pattern.fullmatch(raw[key])):
        bad(key, raw[key], f"expected {limit}")


def _ports(raw: dict, key: str, bad) -> None:
    ports = raw.get(key, [])
    if not isinstance(ports, list):
        bad(key, ports, "must be a list of port names")
        return
    if len(ports) > MAX_PORTS:
        bad(key, ports, f"at most {MAX_PORTS} ports")
    for i, port in enumerate(ports):
        if not (isinstance(port, str) and PORT_RE.fullmatch(port)):
            bad(f"{key}[{i}]", port, "expected a port name of 1..32 of a-z 0-9 _ (starting a-z)")
    if len(set(map(str, ports))) != len(ports):
        bad(key, ports, "port names must be unique")


def _resources(resources: Any, bad) -> None:
    if not isinstance(resources, dict):
        bad("resources", resources, "must be a JSON object")
        return
    for key, value in resources.items():
        if key not in RESOURCE_LIMITS:
            bad(f"resources.{key}", value, f"unknown resource; known: "
                f"{', '.join(RESOURCE_LIMITS)}")
            continue
        lo, hi = RESOURCE_LIMITS[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not lo < value <= hi:
            bad(f"resources.{key}", value, f"must be a number in ({lo:g}, {hi:g}]")


def library(*dirs: str | Path) -> dict[str, ModuleInfo]:
    """Every module package directly under ``dirs`` (the shipped library first) by name.

    A package with a bad manifest raises its ManifestError; two packages with one name are
    a ValueError naming both.
    """
    found: dict[str, ModuleInfo] = {}
    for root in (LIBRARY, *map(Path, dirs)):
        if not Path(root).is_dir():
            raise ValueError(f"module library {root}: not a directory")
        for info_file in sorted(Path(root).glob("*/info.json")):
            info = load_info(info_file.parent)
            if info.name in found and found[info.name].path != info.path:
                raise ValueError(f"module name {info.name!r} is used by both "
                                 f"{found[info.name].path} and {info.path}")
            found[info.name] = info
    return found
