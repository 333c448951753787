"""TOML configs for subcommands: a file's keys fill a dataclass, flags given override them."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: config file not found")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML ({exc})") from None


def config_from(cls: type[T], args: argparse.Namespace, section: str | None = None) -> T:
    """Build `cls` from `args.config` (optional TOML) overlaid with non-None flags of `args`."""
    names = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        data = load_toml(args.config)
        if section:
            data = data.get(section, {})
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{args.config}: unknown keys {unknown}; known: {sorted(names)}")
        values.update(data)
    for name in names:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = v
    return cls(**values)
