"""Engine semantics with rule-based units: hand-checkable call traces."""

from __future__ import annotations

import pytest

from tests.trainer.graph_helpers import CountEnv, acts, events_of, first_successor, rule, spec
from trainer.library.graph import Decision, GraphRuntimeError, PolicyGraph, TraceWriter
from trainer.library.graph.graph_errors import DeadlineMissed


def run(graph_spec, units, length=10):
    trace = TraceWriter()
    graph = PolicyGraph(graph_spec, units, trace=trace)
    result = graph.run_episode(CountEnv(length))
    return graph, trace, result


def test_delegate_act_and_voluntary_return():
    # a acts 3 times, then returns; the manager calls a again each time.
    def a(obs, ctx):
        return Decision.ret() if ctx.k >= 3 else Decision.act(1)

    s = spec({"m": {"edges": ("a",)}, "a": {}})
    _, trace, result = run(s, {"m": rule("m", first_successor), "a": rule("a", a)}, length=7)
    assert result.ret == 7 and result.steps == 7
    assert events_of(trace, "call", "return") == [
        ("call", 0, "m"), ("return", 3, "a"), ("call", 3, "m"), ("return", 6, "a"),
        ("call", 6, "m")]
    assert [e["step"] for e in trace.events if e["event"] == "act"] == list(range(7))
    assert trace.events[-1]["event"] == "episode_end" and trace.events[-1]["reward"] == 7


def test_forced_return_at_k_max():
    s = spec({"m": {"edges": ("a", "b")}, "a": {"k_max": 4}, "b": {"k_max": 2}})
    turn = {"n": 0}

    def alternate(obs, ctx):
        turn["n"] += 1
        return Decision.delegate("a" if turn["n"] % 2 else "b")

    _, trace, _ = run(s, {"m": rule("m", alternate), "a": rule("a", acts(0)),
                          "b": rule("b", acts(2))}, length=12)
    forced = [(e["step"], e["unit"], e["k"]) for e in trace.events
              if e["event"] == "forced_return"]
    # the episode ends at step 12, before b's second invocation would be force-returned
    assert forced == [(4, "a", 4), (6, "b", 2), (10, "a", 4)]
    actors = [e["by"] for e in trace.events if e["event"] == "act"]
    assert actors == ["a"] * 4 + ["b"] * 2 + ["a"] * 4 + ["b"] * 2


def test_return_before_k_min_is_refused_then_unit_acts():
    def eager(obs, ctx):
        return Decision.ret() if ctx.can_return or ctx.refused is None else Decision.act(0)

    s = spec({"m": {"edges": ("a",)}, "a": {"k_min": 2}})
    _, trace, _ = run(s, {"m": rule("m", first_successor), "a": rule("a", eager)}, length=4)
    kinds = [(e["event"], e["step"]) for e in trace.events if e["event"] != "act"]
    # k=0 and k=1: refused, then acts; k=2: the return is allowed.
    assert kinds[:6] == [("episode_start", 0), ("call", 0), ("refused", 0), ("refused", 1),
                         ("return", 2), ("call", 2)]
    assert all(e["kind"] == "return" for e in trace.events if e["event"] == "refused")


def test_repeating_a_refused_return_is_an_error():
    s = spec({"m": {"edges": ("a",)}, "a": {"k_min": 1}})
    with pytest.raises(GraphRuntimeError, match="repeated a refused return"):
        run(s, {"m": rule("m", first_successor), "a": rule("a", lambda o, c: Decision.ret())})


def test_root_cannot_return():
    s = spec({"m": {}})
    calls = []

    def root(obs, ctx):
        calls.append(ctx.can_return)
        return Decision.act(0) if ctx.refused else Decision.ret()

    _, trace, _ = run(s, {"m": rule("m", root)}, length=2)
    assert calls == [False, False, False, False]
    assert sum(e["event"] == "refused" for e in trace.events) == 2


def test_max_depth_refuses_deeper_call():
    def a(obs, ctx):
        return Decision.act(1) if ctx.refused == "delegate" else Decision.delegate("b")

    s = spec({"m": {"edges": ("a",)}, "a": {"edges": ("b",)}, "b": {}}, max_depth=1)
    _, trace, _ = run(s, {"m": rule("m", first_successor), "a": rule("a", a),
                          "b": rule("b", acts(2))}, length=3)
    refused = [e for e in trace.events if e["event"] == "refused"]
    assert [(e["unit"], e["kind"], e["to"]) for e in refused] == [("a", "delegate", "b")] * 3
    assert {e["by"] for e in trace.events if e["event"] == "act"} == {"a"}


def test_depth_two_is_allowed_with_max_depth_two():
    s = spec({"m": {"edges": ("a",)}, "a": {"edges": ("b",)}, "b": {}}, max_depth=2)
    a = rule("a", lambda o, c: Decision.delegate("b"))
    _, trace, _ = run(s, {"m": rule("m", first_successor), "a": a, "b": rule("b", acts(2))}, 2)
    assert [e["depth"] for e in trace.events if e["event"] == "act"] == [2, 2]


def test_absent_edge_is_an_error_naming_the_edge():
    s = spec({"m": {"edges": ("a", "b")}, "a": {}, "b": {}})
    units = {"m": rule("m", first_successor), "a": rule("a", lambda o, c: Decision.delegate("b")),
             "b": rule("b", acts(0))}
    with pytest.raises(GraphRuntimeError, match="absent edge 'a' -> 'b'"):
        run(s, units)


def test_learned_termination_returns_once_k_min_reached():
    unit = rule("a", acts(1))
    unit.termination = lambda obs: 1.0
    s = spec({"m": {"edges": ("a",)}, "a": {"k_min": 3}})
    _, trace, _ = run(s, {"m": rule("m", first_successor), "a": unit}, length=7)
    returns = [(e["step"], e["reason"]) for e in trace.events if e["event"] == "return"]
    assert returns == [(3, "termination"), (6, "termination")]


def test_deadline_miss_hands_invocation_to_fallback_until_next_call():
    misses = {"left": 1}

    def flaky(obs, ctx):
        if ctx.k == 0 and misses["left"]:
            misses["left"] -= 1
            raise DeadlineMissed("r", 0.01, 0.01)
        return Decision.act(2)

    s = spec({"m": {"edges": ("r",)}, "r": {"k_min": 1, "k_max": 3, "fallback": "f",
                                              "placement": "desktop"}, "f": {}})
    graph, trace, result = run(s, {"m": rule("m", first_successor), "r": rule("r", flaky),
                                   "f": rule("f", acts(0))}, length=6)
    assert result.fallbacks == 1 and graph.fallbacks == 1
    fb = [e for e in trace.events if e["event"] == "fallback"]
    assert [(e["step"], e["frm"], e["to"]) for e in fb] == [(0, "r", "f")]
    # the first invocation of r is finished by f; the next call boundary goes back to r
    assert [e["by"] for e in trace.events if e["event"] == "act"] == ["f"] * 3 + ["r"] * 3


def test_real_time_holding_repeats_last_action():
    import time

    def slow(obs, ctx):
        time.sleep(0.012)
        return Decision.act(int(obs[0]) % 3)

    s = spec({"m": {}})
    graph = PolicyGraph(s, {"m": rule("m", slow)}, control_period_s=0.005)
    res = graph.run_episode(CountEnv(12))
    # every decision after the first lets at least two 5 ms periods pass with the last action
    assert res.steps == 12 and res.held_steps >= 2 * (res.decisions - 1) - 2
    assert res.decisions < 12 and res.decisions + res.held_steps >= 12


def test_missing_unit_is_refused():
    with pytest.raises(ValueError, match="'a' is in the graph but was not provided"):
        PolicyGraph(spec({"m": {"edges": ("a",)}, "a": {}}), {"m": rule("m", first_successor)})
