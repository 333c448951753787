"""Typed config files: each file's tables and keys are declared once, then loaded, checked
and documented from that one declaration.

A :class:`Table` lists its :class:`Key` s (name, kind, default, description). A kind checks
one value strictly — :class:`Int` refuses ``"7600"``, ``5.5`` and ``true``; :class:`Float`
takes ints; :class:`Str` may restrict to choices — and names what it allows. Loading refuses
unknown tables and keys, listing the known ones, and every error is one :class:`ConfigError`
line naming the file, the table and key, the value and what is allowed::

    device.toml: [server] port = '7600': expected an integer 1..65535
    device.toml: [contrl]: unknown table; known: server, encoder, capture, control, actuator

Tables built by :func:`table_of` take their keys' defaults from a dataclass, so the defaults
live in one place, and :meth:`Table.check` returns an instance of it. :func:`load_with_args`
serves argparse commands: a TOML file's values, overridden by the flags that were given.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
from abc import abstractmethod
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A config file or value that does not match its schema; the message is one line."""


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: The default of a key that must be given.
REQUIRED: Any = _Required()


class _Hidden:
    def __repr__(self) -> str:
        return "(not shown)"


_HIDDEN = _Hidden()


def _where(path: Sequence[str]) -> str:
    return f"[{'.'.join(path)}] " if path else ""


def _fail(path: Sequence[str], key: str, value: Any, expected: str) -> ConfigError:
    return ConfigError(f"{_where(path)}{key} = {value!r}: expected {expected}")


class Kind(Protocol):
    """What a key may hold: checks one value, and names what it allows."""

    type_name = "value"

    @abstractmethod
    def check(self, value: Any, path: Sequence[str], key: str) -> Any:
        """The value, normalised; ConfigError naming ``path`` and ``key`` otherwise."""

    def allowed(self) -> str:
        """What the kind allows beyond its type ("1..65535", "gl, numpy"), or ""."""
        return ""

    def describe(self) -> str:
        """The expectation in an error message: "an integer 1..65535"."""
        article = "an" if self.type_name[0] in "aeiou" else "a"
        return f"{article} {self.type_name} {self.allowed()}".rstrip()

    def render(self, value: Any) -> str:
        """A default value as TOML text."""
        return _toml(value)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _bounds(lo: Any, hi: Any, fmt: Callable[[Any], str], lo_open: bool = False,
            hi_open: bool = False) -> str:
    if lo is not None and hi is not None:
        if not lo_open and not hi_open:
            return f"{fmt(lo)}..{fmt(hi)}"
        return f"in {'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {fmt(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {fmt(hi)}"
    return ""


@dataclasses.dataclass(frozen=True)
class Bool(Kind):
    """``true`` or ``false`` (never 0 or 1)."""

    type_name = "boolean"

    def check(self, value: Any, path: Sequence[str], key: str) -> bool:
        if not isinstance(value, bool):
            raise _fail(path, key, value, "true or false")
        return value

    def describe(self) -> str:
        return "true or false"


@dataclasses.dataclass(frozen=True)
class Int(Kind):
    """An integer within ``lo``..``hi`` (each optional); ``hex`` shows limits as 0x0000."""

    lo: int | None = None
    hi: int | None = None
    hex: bool = False
    type_name = "integer"

    def check(self, value: Any, path: Sequence[str], key: str) -> int:
        if (isinstance(value, bool) or not isinstance(value, int)
                or (self.lo is not None and value < self.lo)
                or (self.hi is not None and value > self.hi)):
            raise _fail(path, key, value, self.describe())
        return value

    def allowed(self) -> str:
        return _bounds(self.lo, self.hi, self._fmt)

    def _fmt(self, v: int) -> str:
        return f"0x{v:04x}" if self.hex else str(v)

    def render(self, value: Any) -> str:
        return self._fmt(value) if isinstance(value, int) and not isinstance(value, bool) \
            else _toml(value)


@dataclasses.dataclass(frozen=True)
class Float(Kind):
    """A finite number (an integer is taken as one) within optional, open or closed bounds."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    type_name = "number"

    def check(self, value: Any, path: Sequence[str], key: str) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            v = float(value) if isinstance(value, float) or abs(value) < 2**63 else math.inf
            ok = (math.isfinite(v)
                  and (self.lo is None or (v > self.lo if self.lo_open else v >= self.lo))
                  and (self.hi is None or (v < self.hi if self.hi_open else v <= self.hi)))
        if not ok:
            raise _fail(path, key, value, self.describe())
        return float(value)

    def allowed(self) -> str:
        return _bounds(self.lo, self.hi, lambda v: f"{v:g}", self.lo_open, self.hi_open)


@dataclasses.dataclass(frozen=True)
class Str(Kind):
    """A string: one of ``choices``, or matching ``pattern`` (full match), or any; with
    ``min_len``..``max_len`` characters. ``hint`` says in words what ``pattern`` allows
    ("an ISO 3166 country code like 'GB'")."""

    choices: tuple[str, ...] = ()
    pattern: str | None = None
    min_len: int = 0
    max_len: int | None = None
    hint: str = ""
    secret: bool = False  # errors do not repeat the value
    type_name = "string"

    def check(self, value: Any, path: Sequence[str], key: str) -> str:
        if (not isinstance(value, str)
                or (self.choices and value not in self.choices)
                or (self.pattern is not None and not re.fullmatch(self.pattern, value))
                or len(value) < self.min_len
                or (self.max_len is not None and len(value) > self.max_len)):
            raise _fail(path, key, _HIDDEN if self.secret else value, self.describe())
        return value

    def allowed(self) -> str:
        if self.choices:
            return ", ".join(c or '""' for c in self.choices)
        if self.hint:
            return self.hint
        parts = [f"matching {self.pattern}"] if self.pattern else []
        if self.max_len is not None:
            parts.append(f"{self.min_len}..{self.max_len} characters")
        elif self.min_len:
            parts.append("non-empty" if self.min_len == 1 else f"{self.min_len}+ characters")
        return ", ".join(parts)

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.allowed() == "non-empty":
            return "a non-empty string"
        return self.hint or super().describe()


@dataclasses.dataclass(frozen=True)
class List(Kind):
    """A list whose items are each of kind ``item``; ``length`` fixes how many."""

    item: Kind
    length: int | None = None

    @property
    def type_name(self) -> str:  # type: ignore[override]
        return f"list of {self.item.type_name}s"

    def check(self, value: Any, path: Sequence[str], key: str) -> list[Any]:
        if not isinstance(value, list) or (self.length is not None and len(value) != self.length):
            raise _fail(path, key, value, self.describe())
        return [self.item.check(v, path, f"{key}[{i}]") for i, v in enumerate(value)]

    def allowed(self) -> str:
        parts = [f"{self.length} items"] if self.length is not None else []
        if self.item.allowed():
            parts.append(f"each {self.item.allowed()}")
        return ", ".join(parts)

    def describe(self) -> str:
        n = f"{self.length} " if self.length is not None else ""
        each = f", each {self.item.describe()}" if self.item.allowed() else ""
        return f"a list of {n}{self.item.type_name}s{each}"


@dataclasses.dataclass(frozen=True)
class Either(Kind):
    """A value of the first of ``kinds`` that takes it."""

    kinds: tuple[Kind, ...]

    @property
    def type_name(self) -> str:  # type: ignore[override]
        return " or ".join(k.type_name for k in self.kinds)

    def check(self, value: Any, path: Sequence[str], key: str) -> Any:
        for kind in self.kinds:
            try:
                return kind.check(value, path, key)
            except ConfigError:
                pass
        raise _fail(path, key, value, self.describe())

    def allowed(self) -> str:
        return "; ".join(a for a in (k.allowed() for k in self.kinds) if a)

    def describe(self) -> str:
        return " or ".join(k.describe() for k in self.kinds)


@dataclasses.dataclass(frozen=True)
class AnyTable(Kind):
    """A free-form table (keyword arguments passed on as they are)."""

    type_name = "table"

    def check(self, value: Any, path: Sequence[str], key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise _fail(path, key, value, "a table")
        return dict(value)


class Deferred(Kind):
    """A kind imported when first used (``"package.module:NAME"``), so a file's schema can
    name a table whose module needs libraries only that table's users have."""

    def __init__(self, target: str) -> None:
        self.target = target
        self._kind: Kind | None = None

    def resolve(self) -> Kind:
        """The kind named by the target."""
        if self._kind is None:
            from device.entry_points import resolve

            self._kind = resolve(self.target)
        return self._kind

    def check(self, value: Any, path: Sequence[str], key: str) -> Any:
        """The named kind's check."""
        return self.resolve().check(value, path, key)


def _kind(kind: Kind) -> Kind:
    return kind.resolve() if isinstance(kind, Deferred) else kind


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a table: its kind, default (:data:`REQUIRED` if it must be given), doc."""

    name: str
    kind: Kind
    default: Any = REQUIRED
    doc: str = ""


@dataclasses.dataclass(frozen=True)
class Table(Kind):
    """A table of known keys. ``make`` builds the checked values (by name) into an object;
    without it :meth:`check` returns a dict. A key whose kind is a Table is a sub-table,
    filled from its own defaults when absent unless its default is None or REQUIRED."""

    keys: tuple[Key, ...]
    doc: str = ""
    make: Callable[..., Any] | None = None
    located: bool = False  # make's errors name their own place: no [table] prefix
    type_name = "table"

    def __post_init__(self) -> None:
        names = [k.name for k in self.keys]
        if len(set(names)) != len(names):
            raise TypeError(f"table declares a key twice: {names}")

    def key(self, name: str) -> Key:
        """The declared key ``name``."""
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(name)

    def names(self) -> list[str]:
        """The key names in declaration order."""
        return [k.name for k in self.keys]

    def values(self, mapping: Any, path: Sequence[str] = (), partial: bool = False
               ) -> dict[str, Any]:
        """Checked values for every key, defaults filled in; ConfigError on the first fault.
        ``partial``: a required key may be missing (flags may give it); it is left out."""
        if not isinstance(mapping, Mapping):
            where = f"[{'.'.join(path)}]" if path else "the file"
            raise ConfigError(f"{where} = {mapping!r}: expected a table")
        known = self.names()
        for name, value in mapping.items():
            if name not in known:
                sub = isinstance(value, dict) and any(
                    isinstance(k.kind, (Deferred, *_Nested)) for k in self.keys)
                what = f"[{'.'.join([*path, name])}]: unknown table" if sub else \
                    f"{_where(path)}{name}: unknown key"
                raise ConfigError(f"{what}; known: {', '.join(known)}")
        out: dict[str, Any] = {}
        for k in self.keys:
            if k.name in mapping:
                if isinstance(_kind(k.kind), _Nested):
                    out[k.name] = _kind(k.kind).check(mapping[k.name], [*path, k.name], k.name)
                else:
                    out[k.name] = _kind(k.kind).check(mapping[k.name], path, k.name)
            elif k.default is REQUIRED and partial:
                continue
            elif k.default is REQUIRED:
                target = f"[{'.'.join([*path, k.name])}]" if isinstance(_kind(k.kind), _Nested) \
                    else f"{_where(path)}{k.name}"
                raise ConfigError(f"{target}: missing; expected {_kind(k.kind).describe()}")
            elif k.default is not None and isinstance(_kind(k.kind), Table):
                out[k.name] = _kind(k.kind).check({}, [*path, k.name], k.name)
            else:
                out[k.name] = _fresh(k.default)
        return out

    def check(self, value: Any, path: Sequence[str] = (), key: str = "") -> Any:
        values = self.values(value, path)
        if self.make is None:
            return values
        try:
            return self.make(**values)
        except ValueError as exc:
            raise _prefixed(exc, "" if self.located else _where(path)) from None

    def defaults(self) -> dict[str, Any]:
        """Every key's default (REQUIRED where there is none)."""
        return {k.name: k.default for k in self.keys}


def _prefixed(exc: ValueError, prefix: str) -> ConfigError:
    """``exc`` as a ConfigError (its own class if it is one) with ``prefix`` before it."""
    cls = type(exc) if isinstance(exc, ConfigError) else ConfigError
    return cls(f"{prefix}{exc}")


def _fresh(default: Any) -> Any:
    return list(default) if isinstance(default, list) else \
        dict(default) if isinstance(default, dict) else default


@dataclasses.dataclass(frozen=True)
class Tables(Kind):
    """A table of tables keyed by any name, as ``[units.NAME]``."""

    table: Table
    type_name = "table of tables"

    def check(self, value: Any, path: Sequence[str], key: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise ConfigError(f"[{'.'.join(path)}] = {value!r}: expected a table of tables")
        return {name: self.table.check(body, [*path, name], name) for name, body in value.items()}


@dataclasses.dataclass(frozen=True)
class TableArray(Kind):
    """An array of tables, as ``[[can.frames]]``; checked into a tuple."""

    table: Table
    type_name = "array of tables"

    def check(self, value: Any, path: Sequence[str], key: str) -> tuple[Any, ...]:
        if not isinstance(value, list):
            raise ConfigError(f"[{'.'.join(path)}] = {value!r}: expected an array of tables")
        *head, last = path
        return tuple(self.table.check(body, [*head, f"{last}[{i}]"], key)
                     for i, body in enumerate(value))


_Nested = (Table, Tables, TableArray)


def setting(default: Any = REQUIRED, kind: Kind | None = None, doc: str = "",
            factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field that also declares its config key: ``port: int = setting(7600,
    Int(1, 65535), "TCP port")``. List and dict defaults are copied per instance; ``factory``
    makes other mutable defaults (a sub-table's dataclass)."""
    metadata = {"kind": kind, "doc": doc}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: _fresh(default), metadata=metadata)
    if default is REQUIRED:
        return dataclasses.field(metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def table_of(cls: type, doc: str | None = None, kinds: Mapping[str, Kind] | None = None,
             docs: Mapping[str, str] | None = None) -> Table:
    """The table of a dataclass: one key per field, its default the field's; kind and doc
    from :func:`setting` metadata or from ``kinds``/``docs`` (for a dataclass declared
    elsewhere)."""
    keys = []
    for f in dataclasses.fields(cls):
        kind = (kinds or {}).get(f.name) or f.metadata.get("kind")
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name} declares no config kind")
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = REQUIRED
        text = (docs or {}).get(f.name) or f.metadata.get("doc", "")
        keys.append(Key(f.name, kind, default, text))
    if doc is None:  # the first line of the class's own docstring (not dataclass's signature)
        own = cls.__doc__ or ""
        doc = "" if own.startswith(f"{cls.__name__}(") else own.split("\n")[0]
    return Table(tuple(keys), doc, make=cls)


def check_object(table: Table, obj: Any, path: Sequence[str] = ()) -> None:
    """Check the attributes of ``obj`` (e.g. a dataclass built in code) against the table's
    plain keys; None passes for a key whose default is None."""
    for k in table.keys:
        if isinstance(_kind(k.kind), _Nested):
            continue
        value = getattr(obj, k.name)
        if value is None and k.default is None:
            continue
        if isinstance(value, tuple):
            value = list(value)
        _kind(k.kind).check(value, path, k.name)


@dataclasses.dataclass(frozen=True)
class Schema:
    """One kind of config file: its name, its top-level table and what the file is for."""

    kind: str
    table: Table
    doc: str


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; FileNotFoundError or ConfigError (naming the file) otherwise."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not a config file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None


def load(table: Table | Schema, path: str | Path) -> Any:
    """Read ``path`` and check it against the table; errors name the file."""
    table = table.table if isinstance(table, Schema) else table
    return check_file(table, read_toml(path), path)


def check_file(table: Table, mapping: Mapping[str, Any], path: str | Path) -> Any:
    """Check an already-read file's contents; errors name the file."""
    try:
        return table.check(mapping)
    except ValueError as exc:
        raise _prefixed(exc, f"{path}: ") from None


#: The namespace attribute where :func:`flags_from_schema` records the flags given.
GIVEN = "_flags_given"


def load_with_args(table: Table, path: str | Path | None, args: argparse.Namespace,
                   flags: Mapping[str, str] | None = None) -> Any:
    """The table checked from ``path`` (optional) overlaid with the flags of ``args`` that
    were given: those :func:`flags_from_schema` recorded, or else every one not None.
    ``flags`` maps a key to its flag for messages (default ``--key-name``). The file is
    checked on its own first, so its mistakes name it."""
    raw: dict[str, Any] = {}
    if path:
        raw = read_toml(path)
        try:
            table.values(raw, partial=True)  # required keys may come from the flags
        except ValueError as exc:
            raise _prefixed(exc, f"{path}: ") from None
    recorded = getattr(args, GIVEN, None)
    given = {n: getattr(args, n) for n in table.names()
             if (n in recorded if recorded is not None else getattr(args, n, None) is not None)}
    merged = {**raw, **given}
    for k in table.keys:
        if k.default is REQUIRED and k.name not in merged:
            flag = (flags or {}).get(k.name, "--" + k.name.replace("_", "-"))
            raise ConfigError(f"{flag} is required (or {k.name} = ... in --config FILE)")
    return table.check(_as_toml(merged))


def flags_from_schema(parser: argparse.ArgumentParser, table: Table) -> None:
    """Let ``--config`` supply the options of ``parser`` that are keys of ``table``: each
    such flag takes its default from the schema (a required key's flag is no longer
    required: the file may give it) and records, when given, that it was (see
    :func:`load_with_args`)."""
    for action in parser._actions:
        if action.dest not in table.names() or not action.option_strings:
            continue
        default = table.key(action.dest).default
        if default is REQUIRED:
            action.required, action.default = False, None
            action.help = f"{action.help or ''} (required, here or in --config)".lstrip()
        else:
            action.default = _fresh(default)
        action.__class__ = _recording(type(action))
    parser.set_defaults(**{GIVEN: frozenset()})


def _recording(cls: type[argparse.Action]) -> type[argparse.Action]:
    class Recorded(cls):  # type: ignore[valid-type, misc]
        def __call__(self, parser: Any, namespace: Any, values: Any,
                     option_string: str | None = None) -> None:
            super().__call__(parser, namespace, values, option_string)
            setattr(namespace, GIVEN, {*getattr(namespace, GIVEN, ()), self.dest})

    Recorded.__name__ = f"Recorded{cls.__name__}"
    return Recorded


def _as_toml(values: Mapping[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def markdown(schema: Schema, level: int = 2) -> str:
    """The reference of one file kind: a Markdown section, one key table per TOML table."""
    head = "#" * level
    out = [f"{head} {schema.kind}", "", schema.doc, ""]
    for title, table in _walk(schema.table, []):
        out += [f"{head}# {title}", ""]
        if table.doc:
            out += [table.doc, ""]
        out += _key_table(table)
    return "\n".join(out).rstrip() + "\n"


def _walk(table: Table, path: list[str], array: bool = False) -> list[tuple[str, Table]]:
    found: list[tuple[str, Table]] = []
    if any(not isinstance(_kind(k.kind), _Nested) for k in table.keys):
        name = ".".join(path)
        title = (f"`[[{name}]]`" if array else f"`[{name}]`") if path else "top level"
        found.append((title, table))
    for k in table.keys:
        if isinstance(_kind(k.kind), Table):
            found += _walk(_kind(k.kind), [*path, k.name])
        elif isinstance(_kind(k.kind), Tables):
            found += _walk(_kind(k.kind).table, [*path, k.name, "NAME"])
        elif isinstance(_kind(k.kind), TableArray):
            found += _walk(_kind(k.kind).table, [*path, k.name], array=True)
    return found


def _key_table(table: Table) -> list[str]:
    rows = ["| key | type | default | allowed | description |", "|---|---|---|---|---|"]
    for k in table.keys:
        if isinstance(_kind(k.kind), _Nested):
            continue
        if k.default is REQUIRED:
            default = "required"
        elif k.default is None:
            default = "unset"
        else:
            default = f"`{_kind(k.kind).render(k.default)}`"
        cells = [f"`{k.name}`", _kind(k.kind).type_name, default, _kind(k.kind).allowed(), k.doc]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return [*rows, ""]
