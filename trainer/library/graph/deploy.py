"""Run a graph config locally or split across device and desktop.

Split mode treats this process as the device: it runs the environment, the engine and every
``placement = "device"`` unit. Desktop units run in a separate server process
(``pinfactory serve CONFIG --handler graph``, started by ``trainer.library.serve.launcher``); each
edge to them crosses real TCP on loopback through a ``WallClockShim`` with the config's network
preset. Local mode builds every unit in-process (no network).
"""

from __future__ import annotations

import os
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any, Literal

from trainer.library.graph.build import build_unit
from trainer.library.graph.call_trace import TraceWriter
from trainer.library.graph.engine import PolicyGraph
from trainer.library.graph.graph_config import GraphConfig
from trainer.library.graph.remote import LoopThread, RemoteUnit
from trainer.library.graph.units import Unit

Mode = Literal["local", "split"]


@dataclass
class Deployment:
    """A running graph and what it holds open (server process, shim, connections)."""

    graph: PolicyGraph
    remotes: dict[str, RemoteUnit] = field(default_factory=dict)
    shim: Any = None
    _stack: ExitStack = field(default_factory=ExitStack)

    def close(self) -> None:
        """Close connections, the shim and the server process."""
        self._stack.close()

    def __enter__(self) -> Deployment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def deploy(cfg: GraphConfig, config_path: str, *, mode: Mode = "local",
           trace: TraceWriter | None = None, seed: int = 0,
           trust_pickle: bool = False) -> Deployment:
    """Build the graph for ``mode``; use as a context manager so everything is torn down.

    ``trust_pickle`` lets sb3 units load SB3 ``.zip`` files (pickles), here and in the unit
    server of ``split`` mode."""
    if mode not in ("local", "split"):
        raise ValueError(f"mode={mode!r} is not one of local, split")
    spec = cfg.spec
    desktop = [n for n, u in spec.units.items() if u.placement == "desktop"] if mode == "split" \
        else []
    units: dict[str, Unit] = {n: build_unit(u, cfg.base_dir, trust_pickle=trust_pickle)
                              for n, u in spec.units.items() if n not in desktop}
    dep = Deployment(graph=None)  # type: ignore[arg-type]
    try:
        if desktop:
            _start_remote(dep, cfg, config_path, desktop, units, seed, trust_pickle)
        period = cfg.env.get("control_period_ms")
        dep.graph = PolicyGraph(spec, units, trace=trace, seed=seed,
                                control_period_s=None if period is None else period / 1e3,
                                hold_action=cfg.env.get("hold", "last"))
    except BaseException:
        dep.close()
        raise
    return dep


def _start_remote(dep: Deployment, cfg: GraphConfig, config_path: str, names: list[str],
                  units: dict[str, Unit], seed: int, trust_pickle: bool = False) -> None:
    from trainer.library.net import WallClockShim, preset
    from trainer.library.serve.launcher import ServerProcess, serve_command

    trust = ("--trust-pickle",) if trust_pickle else ()
    server = ServerProcess(serve_command("graph", config_path, "--units", ",".join(names),
                                         "--port", "0", *trust),
                           env={**os.environ, "OMP_NUM_THREADS": "1"},
                           name=f"unit server for {', '.join(names)}")
    dep._stack.enter_context(server)
    port = server.port
    loop = LoopThread()
    dep._stack.callback(loop.close)
    edge = preset(cfg.network.get("preset", "wifi-normal"))
    shim = WallClockShim(("127.0.0.1", port), edge, seed=cfg.network.get("seed", seed))
    host, shim_port = loop.call(shim.start(), 10.0)
    dep._stack.callback(lambda: loop.call(shim.close(), 10.0))
    dep.shim = shim
    for name in names:
        deadline = cfg.spec.units[name].deadline_ms
        remote = RemoteUnit(name, cfg.spec, loop,
                            deadline_s=None if deadline is None else deadline / 1e3)
        remote.connect(host, shim_port)
        dep._stack.callback(remote.close)
        dep.remotes[name] = remote
        units[name] = remote

