"""A policy graph as a routed service: observations in, actions out, a live call trace.

The environment service sends ``{"obs", "reward", "done", "episode", "step", "seq",
"t_send_ns"}`` on its ``observation`` output; the agent answers on ``action`` with
``{"action", "seq", "t_send_ns", "t_recv_ns", "t_reply_ns"}`` (the bridge's ACTION timestamps,
so the environment's ``LatencyTracer`` measures the link). The engine's call trace goes to
``STATE/metrics/NAME.trace.jsonl``, one event a line, flushed as written.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from trainer.library.graph.call_trace import TraceWriter
from trainer.services.host_daemon.service_context import ServiceContext


class FlushingTraceWriter(TraceWriter):
    """A TraceWriter whose file is readable line by line while the graph runs."""

    def emit(self, event: str, **fields: Any) -> None:
        super().emit(event, **fields)
        if self._file is not None:
            self._file.flush()


def run_graph_agent(ctx: ServiceContext, config_path: str | Path) -> int:
    """Serve the graph config at ``config_path`` on the routed observation/action ports."""
    from trainer.library.graph.deploy import deploy
    from trainer.library.graph.graph_config import load_config

    cfg = load_config(config_path)
    trace_path = ctx.metrics_path.with_name(f"{ctx.name}.trace.jsonl")
    mode = "split" if any(u.placement == "desktop" for u in cfg.spec.units.values()) else "local"
    with FlushingTraceWriter(trace_path, keep=False) as trace, \
            deploy(cfg, str(config_path), mode=mode, trace=trace) as dep:
        graph = dep.graph
        ctx.connect()
        ctx.metric({"type": "agent", "graph": str(config_path), "mode": mode,
                    "units": list(cfg.spec.units), "root": cfg.spec.root})
        in_episode = False
        while not ctx.stopping.is_set():
            msg = ctx.recv(0.2)
            if msg is None or msg.port != "observation":
                continue
            t_recv = time.monotonic_ns()
            obs = msg.data
            if obs.get("step", 0) == 0:
                if in_episode:
                    graph.end_episode(reason="restarted")
                graph.reset()
                in_episode = True
            else:
                graph.record(float(obs.get("reward", 0.0)))
            if obs.get("done"):
                graph.end_episode()
                in_episode = False
                continue
            action = graph.act(np.asarray(obs["obs"], dtype=np.float32))
            ctx.send("action", {"action": np.asarray(action).tolist(), "seq": obs.get("seq"),
                                "t_send_ns": obs.get("t_send_ns"), "t_recv_ns": t_recv,
                                "t_reply_ns": time.monotonic_ns()})
    return 0


def run_config(ctx: ServiceContext) -> int:
    """Entry of the ``policy-graph`` module: ``params.config`` is a graph TOML file."""
    if not ctx.params.get("config"):
        raise ValueError(f"service {ctx.name!r}: params.config (a graph TOML file) is required")
    return run_graph_agent(ctx, ctx.params["config"])


def run_unit(ctx: ServiceContext) -> int:
    """Entry of a ``policy-unit`` module deployed alone: a one-unit graph of its unit table."""
    from trainer.services.host_daemon.wiring import write_graph_toml

    unit = json.loads((ctx.module_dir / "info.json").read_text())["unit"]
    path = write_graph_toml(ctx.work_dir / "graph.toml",
                            {"graph": {"root": ctx.name}, "units": {ctx.name: unit}})
    return run_graph_agent(ctx, path)
