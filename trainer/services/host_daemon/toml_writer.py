"""A small, correct TOML writer for the configs the host writes (graph.toml, device.toml).

``dumps`` turns a mapping of str keys into TOML 1.0 text that ``tomllib.loads`` reads back as
the same mapping: every key is bare only when it is made of ``A-Za-z0-9_-``, and otherwise a
quoted basic string; every string is a basic string with ``\\``, ``"`` and every control
character escaped. So a key or value such as ``"]\\n[evil]"`` stays one key or value and can
never open a table. Nested mappings become ``[a.b]`` tables (inline tables inside arrays).
``None`` (TOML has no null), any other type TOML lacks and a key that is not a str are a
TypeError.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
            "\r": "\\r"}


def dumps(doc: Mapping[str, Any]) -> str:
    """``doc`` as TOML text (a root table); TypeError for a value TOML cannot hold."""
    lines: list[str] = []
    _table(doc, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def key(name: Any) -> str:
    """One key, bare where TOML allows it and a quoted basic string otherwise."""
    if not isinstance(name, str):
        raise TypeError(f"TOML keys are strings, got {name!r}")
    return name if BARE_KEY.fullmatch(name) else string(name)


def string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = []
    for ch in text:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def value(v: Any) -> str:
    """One inline TOML value (mappings as inline tables)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"TOML has no value for {v!r} ({type(v).__name__})")


def _table(table: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    subtables = []
    for k, v in table.items():
        if isinstance(v, Mapping):
            subtables.append((k, v))
        else:
            lines.append(f"{key(k)} = {value(v)}")
    for k, v in subtables:
        sub = [*path, k]
        lines += ["", "[" + ".".join(key(p) for p in sub) + "]"]
        _table(v, sub, lines)
