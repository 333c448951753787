"""Shared command-line pieces: argparse types that turn a bad value into one error line, and
the no-overwrite-without-``--force`` rule.

argparse reports an ``ArgumentTypeError`` as ``pinfactory CMD: error: argument --port: ...``
and exits with status 2, so a mistake never reaches the code that would raise on it. This
module imports only the standard library; ``trainer.commands.options`` re-exports it (``device``
may not import ``trainer``, so the one definition lives here).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path

MAX_PORT = 65535


def _integer(text: str) -> int:
    try:
        return int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def port_number(text: str) -> int:
    """A TCP/UDP port, 0..65535 (0: any free port)."""
    value = _integer(text)
    if not 0 <= value <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"port {value} is outside the allowed range "
                                         f"[0, {MAX_PORT}]")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = non_negative_float(text)
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"{value} is outside the allowed range (0, inf)")
    return value


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` with a port 1..65535 (an IPv6 host in brackets: ``[::1]:7600``)."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    value = port_number(port)
    if value == 0:
        raise argparse.ArgumentTypeError(f"{text!r}: port 0 is outside the allowed range "
                                         f"[1, {MAX_PORT}]")
    return host, value


def int_range(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type for an integer in ``[low, high]`` (no upper bound when ``high`` is None)."""
    def parse(text: str) -> int:
        value = _integer(text)
        if value < low or (high is not None and value > high):
            limit = f"[{low}, {high}]" if high is not None else f">= {low}"
            raise argparse.ArgumentTypeError(f"{value} is outside the allowed range {limit}")
        return value

    parse.__name__ = "integer"  # argparse names the type in "invalid <name> value" messages
    return parse


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return int_range(1)(text)


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    return int_range(0)(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{value} is outside the allowed range [0, inf)")
    return value


def refuse_overwrite(path: str | Path, force: bool) -> None:
    """Raise FileExistsError naming ``path`` when it exists and ``force`` is not given."""
    if not force and os.path.lexists(path):
        raise FileExistsError(f"{path} exists; give --force to replace it")


def refuse_earlier_output(directory: str | Path, force: bool, what: str = "run") -> None:
    """Raise FileExistsError when output folder ``directory`` holds files already (an earlier
    ``what``) and ``force`` is not given; a missing or empty folder is fine."""
    path = Path(directory)
    if force or not path.exists():
        return
    if not path.is_dir():
        raise FileExistsError(f"--out {path}: exists and is not a directory")
    if any(path.iterdir()):
        raise FileExistsError(f"--out {path}: holds an earlier {what}; give --force to write "
                              "over it, or another --out")
