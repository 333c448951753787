"""Latency traces: round trip, malformed lines, replay and resampling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from trainer.library.net import (
    ConstantDelay,
    TraceDelay,
    TraceFormatError,
    TraceLoss,
    TraceRecord,
    load_trace,
    trace_link,
    write_trace,
)

RECORDS = (
    TraceRecord(t=0.0, latency_ms=12.5, lost=False),
    TraceRecord(t=20.0, latency_ms=None, lost=True),
    TraceRecord(t=40.0, latency_ms=31.0, lost=False),
    TraceRecord(t=60.0, latency_ms=7.25, lost=False),
)


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "wifi.jsonl"
    write_trace(path, RECORDS)
    assert load_trace(path) == RECORDS


def test_blank_lines_and_defaults(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    path.write_text('{"t": 1, "latency_ms": 3}\n\n{"t": 2, "lost": true}\n')
    assert load_trace(path) == (TraceRecord(1.0, 3.0, False), TraceRecord(2.0, None, True))


@pytest.mark.parametrize(
    "line,field",
    [
        ('{"t": 1, "latency_ms": -3}', "latency_ms"),
        ('{"t": 1, "latency_ms": "fast"}', "latency_ms"),
        ('{"t": 1}', "latency_ms"),
        ('{"latency_ms": 3}', "'t'"),
        ('{"t": "noon", "latency_ms": 3}', "'t'"),
        ('{"t": 1, "latency_ms": 3, "lost": "no"}', "lost"),
        ('{"t": 1, "latency_ms": 3', "JSON"),
        ("[1, 2]", "JSON object"),
    ],
)
def test_malformed_line_names_file_line_and_field(tmp_path: Path, line: str, field: str) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text('{"t": 0, "latency_ms": 1}\n' + line + "\n")
    with pytest.raises(TraceFormatError) as err:
        load_trace(path)
    msg = str(err.value)
    assert f"{path}:2:" in msg and field in msg


def test_empty_trace_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "empty.jsonl"
    path.write_text("\n")
    with pytest.raises(TraceFormatError, match="no records"):
        load_trace(path)


def test_replay_follows_the_recording_and_wraps(tmp_path: Path) -> None:
    path = tmp_path / "t.jsonl"
    write_trace(path, RECORDS)
    link = trace_link(path)
    assert link.delay.latencies_ms == (12.5, 31.0, 7.25)
    assert link.loss.lost == (False, True, False, False)
    rng = np.random.default_rng(0)
    delay = TraceDelay((12.5, 31.0, 7.25), offset=1).sampler(rng)
    assert [delay() for _ in range(5)] == [31.0, 7.25, 12.5, 31.0, 7.25]
    loss = TraceLoss((False, True, False, False), offset=0).sampler(rng)
    assert [loss() for _ in range(5)] == [False, True, False, False, False]


def test_empirical_mode_resamples_the_distribution() -> None:
    lat = tuple(float(x) for x in range(10))
    sample = TraceDelay(lat, mode="empirical").sampler(np.random.default_rng(1))
    x = np.array([sample() for _ in range(20_000)])
    assert set(np.unique(x)) == set(lat)
    assert x.mean() == pytest.approx(4.5, abs=0.1)
    flags = (True,) + (False,) * 3
    lost = TraceLoss(flags, mode="empirical").sampler(np.random.default_rng(1))
    assert np.mean([lost() for _ in range(20_000)]) == pytest.approx(0.25, abs=0.02)


def test_all_lost_trace_and_bad_mode() -> None:
    link = trace_link([TraceRecord(0.0, None, True)])
    assert link.delay == ConstantDelay(0.0) and link.loss.loss_rate == 1.0
    with pytest.raises(ValueError, match="TraceDelay.mode"):
        TraceDelay((1.0,), mode="shuffle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="allowed range"):
        TraceDelay((1.0, -2.0))
