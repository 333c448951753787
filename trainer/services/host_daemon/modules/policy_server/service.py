"""Policy-server service: ``pinfactory serve`` in a child process, its metrics in ours.

The server writes its ``batch`` and ``summary`` records to this service's metrics file; a
server that exits is this service failing (the supervisor restarts it).

Its command line is built here from the declared parameters only (info.json): ``target`` (a
run directory the daemon confined to STATE/runs or a ``--watch`` directory), ``handler``,
``mode``, ``port`` and ``max_batch``. The server listens on 127.0.0.1 and writes metrics to
this service's own file, named "SERVICE: RUN" (the console's name for it); no flag, address
or file path comes from a deploy.
"""

from __future__ import annotations

import time
from pathlib import Path

from trainer.library.serve.launcher import ServerProcess, serve_command
from trainer.services.host_daemon.service_context import ServiceContext


def run(ctx: ServiceContext) -> int:
    """Run ``pinfactory serve`` on ``ctx.params`` until the service is stopped."""
    p = ctx.params
    if not p.get("target"):
        raise ValueError(f"service {ctx.name!r}: params.target (a training run) is required")
    args = ["--host", "127.0.0.1", "--port", str(int(p["port"])),
            "--max-batch", str(int(p["max_batch"])), "--metrics", str(ctx.metrics_path),
            "--name", f"{ctx.name}: {Path(str(p['target'])).name}"]
    if p["handler"] == "heads":
        args += ["--mode", p["mode"]]
    server = ServerProcess(serve_command(p["handler"], p["target"], *args),
                           name=f"policy server {ctx.name}")
    with server:
        ctx.metric({"type": "server", **server.ready})
        while not ctx.stopping.is_set():
            if server._proc is not None and server._proc.poll() is not None:
                raise RuntimeError(f"the policy server exited with status "
                                   f"{server._proc.returncode}")
            time.sleep(0.2)
    return 0
