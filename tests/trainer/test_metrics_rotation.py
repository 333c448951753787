"""Files that stay small: `--metrics` (device run and serve) and the console's trace file
rotate by size with a kept count, so filling them far past the cap keeps the total bounded."""

import json
from pathlib import Path

import pytest

from device.bounded import RotatingWriter
from device.metrics import LiveMetrics
from device.runtime import RunStats
from trainer.library.graph.call_trace import TraceWriter
from trainer.library.serve.batcher import BatchRecord
from trainer.library.serve.policy_server import PolicyServer

CAP, BACKUPS = 4096, 3


def _family(path: Path) -> list[Path]:
    """``path`` and every file rotated from it, newest first."""
    rotated = sorted(path.parent.glob(path.name + ".*"), key=lambda p: int(p.suffix[1:]))
    return ([path] if path.exists() else []) + rotated


def _assert_bounded(path: Path, record_bytes: int) -> list[dict]:
    files = _family(path)
    assert [p.name for p in files] == [path.name] + [f"{path.name}.{i}"
                                                      for i in range(1, BACKUPS + 1)]
    assert all(p.stat().st_size <= CAP for p in files)
    assert sum(p.stat().st_size for p in files) <= (BACKUPS + 1) * CAP
    assert sum(p.stat().st_size for p in files) >= BACKUPS * (CAP - record_bytes)
    records = [json.loads(line) for p in files for line in p.read_text().splitlines()]
    return records  # every line whole: a record is never split across files


def test_a_rotating_writer_filled_far_past_its_cap_stays_bounded(tmp_path):
    path = tmp_path / "m.jsonl"
    with RotatingWriter(path, CAP, BACKUPS) as out:
        for i in range(10_000):  # through a 16 kB budget
            out.write(json.dumps({"i": i}) + "\n")  # ~12 bytes: 120 kB in all
    assert out.rotations > 20
    records = _assert_bounded(path, 20)
    newest = [json.loads(line) for line in path.read_text().splitlines()]
    assert newest[-1] == {"i": 9_999} and len(records) < 10_000


def test_appending_goes_on_from_the_file_there_and_no_backups_means_one_file(tmp_path):
    path = tmp_path / "m.jsonl"
    path.write_text("x" * (CAP - 2) + "\n")
    with RotatingWriter(path, CAP, BACKUPS) as out:
        out.write("yy\n")  # would pass the cap: rotates first
    assert path.read_text() == "yy\n" and (tmp_path / "m.jsonl.1").stat().st_size == CAP - 1
    single = tmp_path / "s.jsonl"
    with RotatingWriter(single, 100, 0) as out:
        for _ in range(100):
            out.write("z" * 9 + "\n")
    assert _family(single) == [single] and single.stat().st_size <= 100
    with pytest.raises(ValueError, match="max_bytes"):
        RotatingWriter(tmp_path / "bad", 0)


class _Sink:
    name = "null"

    def counters(self) -> dict:
        return {"sent": 0}


class _Runtime:
    def __init__(self) -> None:
        self.stats = RunStats()
        self.connected = True
        self.sink = _Sink()


def test_device_run_metrics_rotate(tmp_path):
    path = tmp_path / "device.jsonl"
    rt = _Runtime()
    live = LiveMetrics.to_file(rt, "dev", path, interval_s=1e-9, max_bytes=CAP,
                               backups=BACKUPS)
    for i in range(2_000):
        rt.stats.decisions += 1
        rt.stats.actions += 1
        rt.stats.latency_ms.append(1.0 + i % 7)
        live.tick()
    live.close()
    records = _assert_bounded(path, 400)
    assert records and all(r["type"] == "device" and r["device_id"] == "dev" for r in records)
    assert json.loads(path.read_text().splitlines()[-1])["decisions"] == 2_000


def test_serve_metrics_rotate(tmp_path):
    class Handler:
        kind = "test"

        def summary(self) -> dict:
            return {}

    path = tmp_path / "serve.jsonl"
    with RotatingWriter(path, CAP, BACKUPS) as out:
        server = PolicyServer(Handler(), metrics_out=out, metrics_interval_s=1e9)
        for _ in range(3_000):
            server._record_batch(BatchRecord(size=2, queue_ms=0.25, compute_ms=1.5))
        server.close()
    records = _assert_bounded(path, 300)
    last = json.loads(path.read_text().splitlines()[-1])  # close() wrote a last summary
    assert last["type"] == "summary" and last["batches"] == 3_000
    assert {r["type"] for r in records} == {"batch", "summary"}
    assert len(server.metrics.queue_ms) <= server.metrics.queue_ms.capacity


def test_the_console_trace_file_rotates(tmp_path):
    path = tmp_path / "agent.trace.jsonl"
    with TraceWriter(path, keep=False, max_bytes=CAP, backups=BACKUPS) as trace:
        for step in range(3_000):
            trace.emit("act", episode=1, step=step, unit="boss", depth=0, reward=0.0, action=1)
    records = _assert_bounded(path, 200)
    assert all(r["event"] == "act" for r in records)
    assert json.loads(path.read_text().splitlines()[-1])["step"] == 2_999
