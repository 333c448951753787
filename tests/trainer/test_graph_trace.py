"""Call traces: JSON-lines round trip, the call-sequence printer, the timeline and the CLI."""

from __future__ import annotations

import argparse

import pytest

from tests.trainer.graph_helpers import CountEnv, acts, rule, spec
from trainer.commands import graph as graph_cmd
from trainer.library.graph import Decision, PolicyGraph, TraceWriter, format_trace, read_trace


def _record(path):
    turn = {"n": 0}

    def manager(obs, ctx):
        turn["n"] += 1
        return Decision.delegate("a" if turn["n"] % 2 else "b")

    s = spec({"m": {"edges": ("a", "b")}, "a": {"k_max": 3}, "b": {"k_max": 2}})
    with TraceWriter(path) as trace:
        graph = PolicyGraph(s, {"m": rule("m", manager), "a": rule("a", acts(0)),
                                "b": rule("b", acts(1))}, trace=trace)
        for ep in range(2):
            graph.run_episode(CountEnv(7), seed=ep)
    return trace


def test_trace_round_trip(tmp_path):
    path = tmp_path / "t.jsonl"
    trace = _record(path)
    assert read_trace(path) == trace.events
    assert {e["event"] for e in trace.events} == {"episode_start", "call", "act",
                                                  "forced_return", "episode_end"}
    assert all({"episode", "step", "unit", "reward"} <= e.keys() for e in trace.events)


def test_format_trace_shows_call_sequence(tmp_path):
    trace = _record(tmp_path / "t.jsonl")
    text = format_trace(trace.events)
    lines = text.splitlines()
    assert lines[0] == "episode 0: return 7.00, 7 steps, 3 calls, 0 fallbacks"
    assert lines[1:5] == ["  m [0-7] (episode end)", "    a [0-3] forced", "    b [3-5] forced",
                          "    a [5-7] (episode end)"]
    assert "calls per unit: a=3, b=3" in text
    assert "returns: 4 (4 forced), fallbacks: 0" in text


def test_cli_prints_and_draws(tmp_path, capsys):
    path = tmp_path / "t.jsonl"
    _record(path)
    png = tmp_path / "t.png"
    args = argparse.Namespace(graph_command="trace", file=str(path), png=str(png), max_calls=40)
    assert graph_cmd.run(args) == 0
    out = capsys.readouterr().out
    assert "episode 1: return 7.00" in out and "timeline:" in out
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"


def test_cli_parser_has_both_subcommands():
    p = argparse.ArgumentParser()
    graph_cmd.add_arguments(p)
    assert p.parse_args(["trace", "f.jsonl"]).graph_command == "trace"
    args = p.parse_args(["run", "g.toml", "--mode", "split", "--episodes", "2"])
    assert (args.mode, args.episodes) == ("split", 2)


def test_bad_trace_line_is_named(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"event": "act", "episode": 0, "step": 0, "unit": "m"}\n{"oops": 1}\n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        read_trace(path)


def test_unknown_event_is_refused():
    with pytest.raises(ValueError, match="event='teleport'"):
        TraceWriter().emit("teleport")


def test_the_timeline_explains_its_marks_whatever_its_title(tmp_path):
    from trainer.library.graph.call_trace import timeline_figure

    events = read_trace(_record_path(tmp_path))
    events.insert(3, {"event": "fallback", "episode": 0, "step": 1, "unit": "a", "to": "b",
                      "reason": "deadline"})
    fig = timeline_figure(events, title="active unit per step: t.jsonl")
    (ax,) = fig.axes
    assert ax.get_title() == "active unit per step: t.jsonl"
    assert ax.get_xlabel() == "environment step (episodes concatenated)"
    assert [t.get_text() for t in ax.get_yticklabels()] == ["a", "b"]
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == [
        "the unit acted", "fallback (on the row of the unit fallen back to)", "episode start"]
    # the legend sits below the axes, clear of the title and the bars
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert legend.get_window_extent(renderer).y1 <= ax.get_tightbbox(renderer).y0 + 1
    crosses = [line for line in ax.lines if line.get_marker() == "x"]
    assert len(crosses) == 1 and list(crosses[0].get_ydata()) == [1]  # b's row
    assert sum(line.get_linestyle() == ":" for line in ax.lines) == 1  # the second episode


def _record_path(tmp_path):
    path = tmp_path / "t.jsonl"
    _record(path)
    return path
