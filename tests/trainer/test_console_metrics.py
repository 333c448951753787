"""The console's metrics reader on the records the parts really write: a policy server's
batches and summary, `device run`'s end-of-run line, a link, a call trace; only new lines are
read, and a long history only from its end."""

from __future__ import annotations

import json

from device.runtime import RunStats
from trainer.library.graph.call_trace import TraceWriter
from trainer.library.serve.policy_server import ServerMetrics
from trainer.services.console.metrics_reader import TAIL_BYTES, MetricsReader


def _append(path, *records):
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def test_records_are_filed_by_their_shape(tmp_path):
    metrics = tmp_path / "metrics"
    metrics.mkdir()
    server = ServerMetrics(requests=7, batches=3)
    server.batch_sizes.extend([2, 3, 2])
    server.queue_ms.extend([0.1, 0.2, 0.3])
    _append(metrics / "srv.jsonl", {"type": "batch", "t": 1.0, "size": 2, "queue_ms": 0.1},
            {**server.summary(), "handler": "heads", "sessions": 2, "t": 2.0})
    stats = RunStats(decisions=10, actions=9, timeouts=1, latency_ms=[1.0, 2.0, 3.0])
    watched = tmp_path / "device-run.jsonl"  # what `device run` prints at its end
    _append(watched, {**stats.summary(), "sink": {"sent": 9}})
    _append(metrics / "env.jsonl", {"type": "link", "link": "env <-> agent", "loss": 0.02,
                                    "uplink_ms_p50": 14.0, "t": 3.0})
    with TraceWriter(metrics / "g.trace.jsonl") as trace:
        trace.emit("episode_start", episode=1, step=0, unit="boss", depth=0, reward=0.0)
        trace.emit("act", episode=1, step=0, unit="boss", depth=0, reward=0.0, action=1)
    reader = MetricsReader(metrics, [str(watched)])
    reader.poll()
    snap = reader.snapshot()
    (srv,) = snap["servers"]
    assert srv["requests"] == 7 and srv["batch_size_mean"] == 7 / 3 and srv["sessions"] == 2
    assert srv["last_batch"]["size"] == 2
    assert srv["name"] == "srv"  # a summary without a name: its metrics file's
    _append(metrics / "srv.jsonl", {**server.summary(), "server": "cartpole-run",
                                    "handler": "heads", "t": 3.0})
    reader.poll()
    assert reader.snapshot()["servers"][0]["name"] == "cartpole-run"
    (dev,) = snap["devices"]
    assert dev["decisions"] == 10 and dev["timeouts"] == 1 and dev["sink"] == {"sent": 9}
    assert snap["links"][0]["loss"] == 0.02
    assert [e["event"] for e in snap["traces"]["g"]] == ["episode_start", "act"]
    # only new lines next time; a half-written line waits for its end
    with open(metrics / "env.jsonl", "a") as f:
        f.write('{"type": "link", "link": "env <-> agent", "loss": 0.5')
    reader.poll()
    assert reader.links["env <-> agent"]["loss"] == 0.02
    with open(metrics / "env.jsonl", "a") as f:
        f.write("}\n")
    reader.poll()
    assert reader.links["env <-> agent"]["loss"] == 0.5
    assert len(reader.history["link/env <-> agent/loss"]) == 2


def test_a_long_history_is_read_from_its_end(tmp_path):
    path = tmp_path / "big.jsonl"
    record = {"type": "episode", "episode": 0, "return": 1.0, "pad": "x" * 200}
    n = TAIL_BYTES // 200 * 3
    _append(path, *({**record, "episode": i} for i in range(n)))
    reader = MetricsReader(tmp_path)
    reader.poll()
    episodes = [e for e, _ in reader.episodes["big"]]
    assert episodes[-1] == n - 1 and len(episodes) > 10
