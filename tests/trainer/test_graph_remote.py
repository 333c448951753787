"""Remote units over a real loopback bridge connection, the wire bodies, and fallback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bridge import Data, FeatureMap, Vector, decode_payload, encode
from tests.trainer.graph_helpers import CountEnv, first_successor, rule, spec
from trainer.library.graph import Decision, PolicyGraph, TraceWriter
from trainer.library.graph.remote import (
    LoopThread,
    RemoteUnit,
    UnitHandler,
    decode_decision,
    encode_decision,
    observation_body,
    observation_of,
)
from trainer.library.serve.policy_server import PolicyServer


def _over_the_wire(body):
    wire = bytes(encode(Data(0, 1, body)))
    return decode_payload(wire[0], memoryview(wire)[5:]).body


def test_observations_cross_the_wire_losslessly_as_bridge_bodies():
    vec = np.array([0.1, -2.5, 3e-7, 1e5], np.float64)
    body = observation_body(vec)
    assert isinstance(body, Vector)
    assert np.array_equal(observation_of(_over_the_wire(body)), vec.astype(np.float32))
    img = np.random.default_rng(0).integers(0, 255, (7, 5, 3), dtype=np.uint8)
    body = observation_body(img)
    assert isinstance(body, FeatureMap) and body.data.shape == (3, 7, 5) and body.scale == 1.0
    assert np.array_equal(observation_of(_over_the_wire(body)), img)
    with pytest.raises(ValueError, match="dtype=<U1"):
        observation_body(np.array(["a"]))


def test_decision_codec_round_trip_and_errors():
    s = spec({"m": {"edges": ("a",)}, "a": {}})
    for d in (Decision.act(4), Decision.delegate("a"), Decision.ret()):
        assert decode_decision(encode_decision(d, s), s) == d
    with pytest.raises(ValueError, match="decision kind=7"):
        decode_decision(np.array([7, 0]), s)
    with pytest.raises(ValueError, match="unit index 9"):
        decode_decision(np.array([1, 9]), s)


@pytest.fixture
def loops():
    server_loop, client_loop = LoopThread(), LoopThread()
    yield server_loop, client_loop
    client_loop.close()
    server_loop.close()


def _serve(server_loop, s, units):
    return server_loop.call(PolicyServer(UnitHandler(s, units)).listen("tcp", "127.0.0.1", 0), 10)


def _stop(server_loop, server):
    async def stop():
        server.close()
        await server.wait_closed()

    server_loop.call(stop(), 10)


def test_remote_unit_acts_over_loopback(loops):
    server_loop, client_loop = loops
    s = spec({"m": {"edges": ("r",)}, "r": {"placement": "desktop", "k_max": 5}})
    server = _serve(server_loop, s, {"r": rule("r", lambda o, c: Decision.act(int(o[0]) % 3))})
    remote = RemoteUnit("r", s, client_loop).connect("127.0.0.1", server.port)
    try:
        trace = TraceWriter()
        graph = PolicyGraph(s, {"m": rule("m", first_successor), "r": remote}, trace=trace)
        res = graph.run_episode(CountEnv(8))
        assert res.ret == 8 and len(remote.round_trips_s) == 8
        assert [e["action"] for e in trace.events if e["event"] == "act"] == \
            [0, 1, 2, 0, 1, 2, 0, 1]
    finally:
        remote.close()
        _stop(server_loop, server)


def test_missed_deadline_falls_back_and_recovers_at_next_call(loops):
    server_loop, client_loop = loops

    def slow_at_start(obs, ctx):
        if obs[0] < 1:  # the first decision of the episode is late
            time.sleep(0.25)
        return Decision.act(2)

    s = spec({"m": {"edges": ("r",)},
              "r": {"placement": "desktop", "k_max": 3, "deadline_ms": 60, "fallback": "f"},
              "f": {}})
    server = _serve(server_loop, s, {"r": rule("r", slow_at_start)})
    remote = RemoteUnit("r", s, client_loop, deadline_s=0.06).connect("127.0.0.1", server.port)
    try:
        trace = TraceWriter()
        def local(obs, ctx):  # time passes while the fallback controls; the link recovers
            time.sleep(0.1)
            return Decision.act(0)

        graph = PolicyGraph(s, {"m": rule("m", first_successor), "r": remote,
                                "f": rule("f", local)}, trace=trace)
        res = graph.run_episode(CountEnv(9))
        time.sleep(0.3)  # the late answer arrives and is discarded
        assert res.fallbacks == 1 and remote.misses == 1
        fb = next(e for e in trace.events if e["event"] == "fallback")
        assert (fb["step"], fb["frm"], fb["to"]) == (0, "r", "f") and fb["latency_ms"] >= 55
        actors = [e["by"] for e in trace.events if e["event"] == "act"]
        assert actors == ["f"] * 3 + ["r"] * 6
        # the link keeps working after the late reply
        res2 = graph.run_episode(CountEnv(4))
        assert res2.fallbacks == 1 and res2.ret == 4  # the first decision is slow again
    finally:
        remote.close()
        _stop(server_loop, server)


SPLIT = """
[graph]
root = "m"
max_depth = 1

[units.m]
entry = "tests.trainer.graph_helpers:first_successor"
edges = ["r"]

[units.r]
entry = "tests.trainer.graph_helpers:act_parity"
placement = "desktop"
k_max = 4
deadline_ms = 2000
fallback = "f"

[units.f]
entry = "tests.trainer.graph_helpers:act_parity"

[network]
preset = "ethernet-clean"
seed = 3
"""


def test_split_deployment_runs_desktop_unit_in_a_server_process(tmp_path, monkeypatch):
    from pathlib import Path

    from trainer.library.graph import load_config
    from trainer.library.graph.deploy import deploy

    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    path = tmp_path / "split.toml"
    path.write_text(SPLIT)
    cfg = load_config(path)
    trace = TraceWriter()
    with deploy(cfg, str(path), mode="split", trace=trace) as dep:
        assert set(dep.remotes) == {"r"}
        res = dep.graph.run_episode(CountEnv(6))
        stats = dep.shim.stats()
    assert res.ret == 6 and res.fallbacks == 0
    assert [e["action"] for e in trace.events if e["event"] == "act"] == [0, 1, 2, 0, 1, 2]
    assert stats["uplink"]["delivered"] >= 6 and stats["downlink"]["delivered"] >= 6
    # ethernet-clean: about 2 ms each way
    assert 0.002 < float(np.median(res.latencies_s)) < 0.5
