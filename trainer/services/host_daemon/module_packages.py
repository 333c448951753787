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
  "params": {"env_id": {"type": "string", "default": "CartPole-v1",
                        "pattern": "[A-Za-z][A-Za-z0-9_]*-v[0-9]+"},
             "seed": {"type": "int", "default": 0, "min": 0, "max": 4294967295}}
}
```

``entry`` is ``module:function``; the package directory comes first on the service's
``sys.path``, so ``service:run`` is ``service.py`` beside ``info.json``. A ``policy-unit``
module also has ``unit``: one ``[units.NAME]`` table of a graph config (docs/config.md).

``params`` declares every parameter a deploy may set (docs/host.md, "What a token holder can
do"): a plain value (``true``/``false``, a number, or a name of ``A-Za-z0-9_.+-``) declares a
parameter of that type with that default; an object declares ``type`` (``bool``, ``int``,
``float``, ``string`` or ``path``), ``default`` (none: the deploy must give it), ``min`` and
``max`` (numbers), ``choices``, ``pattern`` and ``max_length`` (strings), and for a path
``within`` (``deploy``: STATE/deploy, the graph configs the host wrote; ``runs``: STATE/runs
and the ``--watch`` directories), ``is`` (``file`` or ``dir``) and ``suffix``. The kinds are
``device.schema``'s (one typed config system); :func:`check_params` checks a deploy's
``params`` against them, confining every path with ``os.path.realpath`` (so a symbolic link
cannot lead out) before anything is written.

``load_info`` checks every field and reports every mistake, one line each
(``PATH: field = value: limit``), in one ``ManifestError``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from device.schema import REQUIRED, Bool, Float, Int, Kind, Str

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
PARAM_TYPES = ("bool", "int", "float", "string", "path")
PARAM_FIELDS = ("type", "default", "min", "max", "choices", "pattern", "max_length", "within",
                "is", "suffix", "doc")
PATH_ROOTS = ("deploy", "runs")
MAX_STRING = 4096
#: A plain string default declares a name: no ``/``, no ``:``, no leading dot, no spaces.
PLAIN_STRING = Str(pattern=r"(?:[A-Za-z0-9][A-Za-z0-9_.+-]{0,255})?",
                   hint="a name of 0..256 of A-Z a-z 0-9 _ . + - (starting A-Z a-z 0-9)")
_TEXT = r"[^\x00-\x1f\x7f]*"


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
    param_specs: dict[str, ParamSpec] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """The manifest as the console and ``host status`` show it."""
        return {"name": self.name, "kind": self.kind, "version": self.version,
                "description": self.description, "entry": self.entry,
                "inputs": list(self.inputs), "outputs": list(self.outputs),
                "resources": self.resources, "params": self.params, "unit": self.unit,
                "param_specs": {n: p.declared for n, p in self.param_specs.items()},
                "path": str(self.path)}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: the kind that checks its value, its default (``REQUIRED``
    where a deploy must give it) and, for a path, the root it is confined to."""

    name: str
    kind: Kind
    default: Any = REQUIRED
    within: str | None = None
    is_dir: bool = False
    suffix: str = ""
    declared: Any = None

    def expected(self, roots: ParamRoots | None = None) -> str:
        """What the value must be, in words (for error messages)."""
        if self.within is None:
            return self.kind.describe()
        what = "a directory" if self.is_dir else \
            f"a file{f' ending {self.suffix}' if self.suffix else ''}"
        where = roots.describe(self.within) if roots else f"the {self.within} directories"
        return f"{what} inside {where} (symbolic links followed)"


@dataclass(frozen=True)
class ParamRoots:
    """The directories path parameters may name, by root (``PATH_ROOTS``)."""

    deploy: tuple[str, ...] = ()
    runs: tuple[str, ...] = ()

    @classmethod
    def of(cls, state_dir: str | Path, run_dirs: Iterable[str | Path] = ()) -> ParamRoots:
        """A host's roots: ``STATE/deploy``; ``STATE/runs`` and each run directory given."""
        state = Path(state_dir)
        return cls(deploy=(str(state / "deploy"),),
                   runs=(str(state / "runs"), *(str(d) for d in run_dirs if Path(d).is_dir())))

    def dirs(self, within: str) -> tuple[str, ...]:
        """The directories of root ``within``."""
        return getattr(self, within)

    def describe(self, within: str) -> str:
        """The root's directories, for an error message."""
        return ", ".join(self.dirs(within)) or f"the {within} directories (none on this host)"


def check_params(info: ModuleInfo, params: Any, roots: ParamRoots | None,
                 where: str = "params") -> dict[str, Any]:
    """``params`` checked against ``info``'s declaration, defaults filled in, every path
    resolved and confined to its root; ValueError, one line naming the field, the value
    and the limit, for an unknown, missing or bad parameter."""
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise ValueError(f"{where} = {_show(params)}: must be an object of module "
                         f"{info.name!r}'s parameters")
    for name, value in params.items():
        if name not in info.param_specs:
            raise ValueError(f"{where}.{_show_key(name)} = {_show(value)}: not a parameter of "
                             f"module {info.name!r} (its parameters: "
                             f"{', '.join(info.param_specs) or 'none'})")
    out: dict[str, Any] = {}
    for name, spec in info.param_specs.items():
        at = f"{where}.{name}"
        if name in params:
            value = spec.kind.check(params[name], (), at)
        elif spec.default is REQUIRED:
            raise ValueError(f"{at}: missing; expected {spec.expected(roots)}")
        else:
            value = spec.default
        if spec.within is not None and value != "":
            value = _confine(value, spec, roots or ParamRoots(), at)
        out[name] = value
    return out


def _confine(value: str, spec: ParamSpec, roots: ParamRoots, at: str) -> str:
    """The real path of ``value`` (relative to a root, or absolute) if it lies inside one of
    the root's directories once every symbolic link is resolved, and is of the declared
    kind; ValueError otherwise."""
    for root in roots.dirs(spec.within or ""):
        real_root = os.path.realpath(root)
        real = os.path.realpath(os.path.join(real_root, value))
        if os.path.commonpath([real_root, real]) != real_root:
            continue
        if (os.path.isdir(real) if spec.is_dir else os.path.isfile(real)) \
                and real.endswith(spec.suffix):
            return real
    raise ValueError(f"{at} = {_show(value)}: must be {spec.expected(roots)}")


def _show(value: Any, limit: int = 120) -> str:
    text = json.dumps(value, default=repr)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _show_key(name: Any) -> str:
    return name if isinstance(name, str) and NAME_RE.fullmatch(name) else _show(name)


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
    specs = _param_specs(raw.get("params"), bad)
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
                      resources=dict(raw.get("resources", {})),
                      params={n: p.default for n, p in specs.items() if p.default is not REQUIRED},
                      unit=raw.get("unit"), param_specs=specs)


def _param_specs(raw: Any, bad) -> dict[str, ParamSpec]:
    specs: dict[str, ParamSpec] = {}
    if not isinstance(raw, dict):
        return specs
    for name, decl in raw.items():
        if not PORT_RE.fullmatch(name):
            bad(f"params.{name}", decl, "expected a parameter name of 1..32 of a-z 0-9 _ "
                "(starting a-z)")
            continue
        spec = _param_spec(name, decl, lambda k, v, limit, n=name: bad(
            f"params.{n}{'.' + k if k else ''}", v, limit))
        if spec is not None:
            specs[name] = spec
    return specs


def _param_spec(name: str, decl: Any, bad) -> ParamSpec | None:
    """One parameter's declaration (a plain default or an object) as a ParamSpec."""
    if isinstance(decl, bool):
        return ParamSpec(name, Bool(), decl, declared={"type": "bool", "default": decl})
    if isinstance(decl, int):
        return ParamSpec(name, Int(-2**63, 2**63 - 1), decl,
                         declared={"type": "int", "default": decl})
    if isinstance(decl, float):
        return ParamSpec(name, Float(), decl, declared={"type": "float", "default": decl})
    if isinstance(decl, str):
        if not re.fullmatch(PLAIN_STRING.pattern or "", decl):
            bad("", decl, f"a plain string default must be {PLAIN_STRING.hint}; declare "
                "anything else ({\"type\": \"string\", \"pattern\": ...})")
            return None
        return ParamSpec(name, PLAIN_STRING, decl, declared={"type": "string", "default": decl})
    if not isinstance(decl, dict):
        bad("", decl, "expected a default (true/false, a number, a name) or a declaration "
            "object with a type")
        return None
    errors = 0

    def fail(key: str, value: Any, limit: str) -> None:
        nonlocal errors
        errors += 1
        bad(key, value, limit)

    for key in decl:
        if key not in PARAM_FIELDS:
            fail(key, decl[key], f"unknown field; known: {', '.join(PARAM_FIELDS)}")
    ptype = decl.get("type")
    if ptype not in PARAM_TYPES:
        fail("type", ptype, f"must be one of {', '.join(PARAM_TYPES)}")
        return None
    allowed = {"bool": (), "int": ("min", "max"), "float": ("min", "max"),
               "string": ("choices", "pattern", "max_length"),
               "path": ("within", "is", "suffix")}[ptype]
    for key in ("min", "max", "choices", "pattern", "max_length", "within", "is", "suffix"):
        if key in decl and key not in allowed:
            fail(key, decl[key], f"not a field of a {ptype} parameter")
    kind = _kind(ptype, decl, fail)
    within = decl.get("within") if ptype == "path" else None
    if ptype == "path" and within not in PATH_ROOTS:
        fail("within", within, f"a path parameter needs within = one of {', '.join(PATH_ROOTS)}")
    if ptype == "path" and decl.get("is", "file") not in ("file", "dir"):
        fail("is", decl.get("is"), "must be file or dir")
    suffix = decl.get("suffix", "")
    if not (isinstance(suffix, str) and re.fullmatch(r"(\.[A-Za-z0-9]{1,16})?", suffix)):
        fail("suffix", suffix, "expected a file suffix like .toml")
    if "doc" in decl and not isinstance(decl["doc"], str):
        fail("doc", decl["doc"], "must be a string")
    default = decl.get("default", REQUIRED)
    if kind is not None and default is not REQUIRED:
        try:
            default = kind.check(default, (), "default")
        except ValueError as exc:
            fail("default", default, str(exc).partition(": ")[2] or str(exc))
    if errors or kind is None:
        return None
    return ParamSpec(name, kind, default, within=within, is_dir=decl.get("is") == "dir",
                     suffix=suffix, declared=dict(decl))


def _kind(ptype: str, decl: dict, fail) -> Kind | None:
    """The ``device.schema`` kind that checks a value of a declared parameter."""
    if ptype == "bool":
        return Bool()
    if ptype in ("int", "float"):
        number = (int,) if ptype == "int" else (int, float)
        bounds = []
        for key in ("min", "max"):
            v = decl.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, number)):
                fail(key, v, f"must be {'an integer' if ptype == 'int' else 'a number'}")
                v = None
            bounds.append(v)
        if None not in bounds and bounds[0] > bounds[1]:
            fail("min", bounds[0], f"must be <= max ({bounds[1]})")
        return Int(*bounds) if ptype == "int" else Float(*bounds)
    max_len = decl.get("max_length", 256 if ptype == "string" else MAX_STRING)
    if isinstance(max_len, bool) or not isinstance(max_len, int) or not 1 <= max_len \
            <= MAX_STRING:
        fail("max_length", max_len, f"must be an integer 1..{MAX_STRING}")
        max_len = 1
    if ptype == "path":
        return Str(pattern=_TEXT, max_len=max_len, hint="a path (no control characters)")
    choices = decl.get("choices", [])
    if not (isinstance(choices, list) and all(isinstance(c, str) for c in choices)):
        fail("choices", choices, "must be a list of strings")
        choices = []
    pattern = decl.get("pattern", _TEXT)
    try:
        re.compile(pattern)
    except (re.error, TypeError):
        fail("pattern", pattern, "must be a regular expression")
        pattern = _TEXT
    if choices:
        return Str(choices=tuple(choices))
    hint = "" if pattern != _TEXT else f"text of 0..{max_len} characters, no control characters"
    return Str(pattern=pattern, max_len=max_len, hint=hint)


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
