"""Latency traces: JSON lines, one record a packet, and delay/loss models that replay them.

Record format (one JSON object a line; blank lines are ignored)::

    {"t": 12.5, "latency_ms": 31.2, "lost": false}
    {"t": 32.5, "latency_ms": null, "lost": true}

``t`` is the send time (any unit, a finite number), ``latency_ms`` the one-way latency of a
delivered packet (a finite number >= 0; may be null or absent when lost), ``lost`` an optional
boolean (default false).

Replay: ``TraceDelay`` yields the latencies of the delivered records and ``TraceLoss`` the lost
flags, each in recorded order from a start offset (drawn from the link's seeded generator
unless ``offset`` pins it), wrapping at the end (``mode="replay"``), or resamples them
independently (``mode="empirical"``: latencies i.i.d. from the empirical distribution, loss
Bernoulli at the recorded rate). Replay keeps each sequence's own temporal structure (delay
drift, loss bursts) but not the pairing of one record's latency with its loss flag.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from trainer.library.net.models import (
    BLOCK_SIZE,
    Bandwidth,
    ConstantDelay,
    DelayToxic,
    LinkModel,
    LossToxic,
    block_sampler,
)

ReplayMode = Literal["replay", "empirical"]
_MODES = ("replay", "empirical")


class TraceFormatError(ValueError):
    """A trace line that is not a valid record; the message names file, line and field."""


@dataclass(frozen=True)
class TraceRecord:
    """One packet of a recorded latency trace."""

    t: float
    latency_ms: float | None
    lost: bool = False


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def parse_record(obj: object, where: str) -> TraceRecord:
    """Validate one decoded JSON value as a record; ``where`` prefixes error messages."""
    if not isinstance(obj, dict):
        raise TraceFormatError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    if "t" not in obj:
        raise TraceFormatError(f"{where}: field 't' is missing")
    if not _number(obj["t"]):
        raise TraceFormatError(f"{where}: field 't' must be a finite number, got {obj['t']!r}")
    lost = obj.get("lost", False)
    if not isinstance(lost, bool):
        raise TraceFormatError(f"{where}: field 'lost' must be true or false, got {lost!r}")
    latency = obj.get("latency_ms")
    if latency is None and not lost:
        raise TraceFormatError(f"{where}: field 'latency_ms' is missing for a delivered packet")
    if latency is not None and (not _number(latency) or latency < 0):
        raise TraceFormatError(
            f"{where}: field 'latency_ms' must be a finite number >= 0, got {latency!r}"
        )
    return TraceRecord(
        t=float(obj["t"]), latency_ms=None if latency is None else float(latency), lost=lost
    )


def load_trace(path: str | os.PathLike[str]) -> tuple[TraceRecord, ...]:
    """Read a JSON-lines trace; raises TraceFormatError naming file, line and field."""
    records = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            where = f"{os.fspath(path)}:{lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise TraceFormatError(f"{where}: not valid JSON ({exc.msg})") from None
            records.append(parse_record(obj, where))
    if not records:
        raise TraceFormatError(f"{os.fspath(path)}: the trace has no records")
    return tuple(records)


def write_trace(path: str | os.PathLike[str], records: Iterable[TraceRecord]) -> None:
    """Write records as JSON lines, the format ``load_trace`` reads."""
    with open(path, "w", encoding="utf-8") as fh:
        for r in records:
            fh.write(json.dumps({"t": r.t, "latency_ms": r.latency_ms, "lost": r.lost}) + "\n")


def _check_mode(owner: str, mode: str) -> None:
    if mode not in _MODES:
        raise ValueError(f"{owner}.mode={mode!r} is not one of {', '.join(_MODES)}")


def _cycle_from(values: tuple, offset: int | None, rng: np.random.Generator) -> Callable:
    n = len(values)
    i = int(rng.integers(n)) if offset is None else offset % n

    def nxt():
        nonlocal i
        v = values[i]
        i = i + 1 if i + 1 < n else 0
        return v

    return nxt


@dataclass(frozen=True)
class TraceDelay(DelayToxic):
    """Delay model replaying (or resampling) recorded latencies."""

    latencies_ms: tuple[float, ...]
    mode: ReplayMode = "replay"
    offset: int | None = None  # replay start index; None draws one from the link's generator

    def __post_init__(self) -> None:
        _check_mode("TraceDelay", self.mode)
        if not self.latencies_ms:
            raise ValueError("TraceDelay.latencies_ms is empty; needs at least one latency")
        for v in self.latencies_ms:
            if not _number(v) or v < 0:
                raise ValueError(f"TraceDelay.latencies_ms holds {v!r}; allowed range [0, inf)")

    @property
    def mean_ms(self) -> float:
        return float(np.mean(self.latencies_ms))

    @property
    def std_ms(self) -> float:
        return float(np.std(self.latencies_ms))

    def sampler(self, rng: np.random.Generator) -> Callable[[], float]:
        if self.mode == "replay":
            return _cycle_from(self.latencies_ms, self.offset, rng)
        values = np.asarray(self.latencies_ms, dtype=float)
        return block_sampler(lambda: values[rng.integers(len(values), size=BLOCK_SIZE)].tolist())


@dataclass(frozen=True)
class TraceLoss(LossToxic):
    """Loss model replaying (or resampling at the recorded rate) recorded lost flags."""

    lost: tuple[bool, ...]
    mode: ReplayMode = "replay"
    offset: int | None = None  # replay start index; None draws one from the link's generator

    def __post_init__(self) -> None:
        _check_mode("TraceLoss", self.mode)
        if not self.lost:
            raise ValueError("TraceLoss.lost is empty; needs at least one record")

    @property
    def loss_rate(self) -> float:
        return sum(self.lost) / len(self.lost)

    def sampler(self, rng: np.random.Generator) -> Callable[[], bool]:
        if self.mode == "replay":
            return _cycle_from(self.lost, self.offset, rng)
        p = self.loss_rate
        return block_sampler(lambda: (rng.random(BLOCK_SIZE) < p).tolist())


def trace_link(
    trace: str | os.PathLike[str] | Iterable[TraceRecord],
    mode: ReplayMode = "replay",
    bandwidth: Bandwidth | None = None,
) -> LinkModel:
    """A link whose delay and loss come from a recorded trace (a path or records)."""
    records = (
        load_trace(trace) if isinstance(trace, str | os.PathLike) else tuple(trace)
    )
    if not records:
        raise ValueError("trace_link: the trace has no records")
    latencies = tuple(r.latency_ms for r in records if not r.lost and r.latency_ms is not None)
    # An all-lost trace never delivers, so its delay is irrelevant.
    delay = TraceDelay(latencies, mode) if latencies else ConstantDelay(0.0)
    return LinkModel(
        delay=delay, loss=TraceLoss(tuple(r.lost for r in records), mode), bandwidth=bandwidth
    )
