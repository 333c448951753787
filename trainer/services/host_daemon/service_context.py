"""Inside one service process: ``python -m trainer.services.host_daemon.service_context SPEC.json``.

The supervisor writes ``SPEC.json`` (the instance name, the module directory and entry, the
parameters, the router socket, the metrics file) and starts this module. It puts the module
directory first on ``sys.path``, imports the entry ``module:function`` and calls it with a
``ServiceContext``. SIGTERM sets ``ctx.stopping``; an entry returns when it sees it (the
supervisor kills what is left after its grace period). An exception is a failed service: its
traceback goes to the service's log and the supervisor restarts it.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from device.entry_points import resolve
from trainer.library.procs import die_with_parent
from trainer.services.host_daemon.local_routing import Message, RouterClient


class ServiceContext:
    """What an entry point gets: its name, parameters, routing and a metrics writer."""

    def __init__(self, spec: dict[str, Any]) -> None:
        self.name: str = spec["name"]
        self.module: str = spec["module"]
        self.module_dir = Path(spec["module_dir"])
        self.params: dict[str, Any] = dict(spec.get("params", {}))
        self.state_dir = Path(spec["state_dir"])
        self.work_dir = Path(spec.get("work_dir") or self.state_dir / "work" / self.name)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = Path(spec["metrics"])
        self.stopping = threading.Event()
        self.log = logging.getLogger(f"service.{self.name}")
        self._router_path = spec.get("router")
        self._router: RouterClient | None = None
        self._metrics = open(self.metrics_path, "a", encoding="utf-8")  # noqa: SIM115

    @property
    def router(self) -> RouterClient:
        """The connection to the host's router (opened on first use)."""
        if self._router is None:
            if not self._router_path:
                raise RuntimeError(f"service {self.name!r}: no router socket was given")
            self._router = RouterClient(self._router_path, self.name)
        return self._router

    def connect(self) -> None:
        """Connect to the router now (so messages routed here from the start arrive)."""
        self.router  # noqa: B018 (the property connects)

    def send(self, port: str, data: Any) -> None:
        """Send ``data`` on this service's output ``port``."""
        self.router.send(port, data)

    def recv(self, timeout: float | None = 0.5) -> Message | None:
        """The next message on any input, or None after ``timeout`` s."""
        return self.router.recv(timeout)

    def metric(self, record: dict[str, Any]) -> None:
        """Append one JSON-lines metrics record (``service`` and ``t`` are added)."""
        self._metrics.write(json.dumps({"service": self.name, "t": time.time(), **record})
                            + "\n")
        self._metrics.flush()

    def close(self) -> None:
        """Close the router connection and the metrics file."""
        if self._router is not None:
            self._router.close()
        self._metrics.close()


def load_entry(module_dir: str | Path, entry: str) -> Any:
    """The callable ``module:function`` with ``module_dir`` first on ``sys.path``."""
    sys.path.insert(0, str(module_dir))
    return resolve(entry)


def main(argv: list[str] | None = None) -> int:
    """Run the service that ``argv[0]`` (a SPEC.json) describes; returns its exit status."""
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(argv[0]).read_text())
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s %(levelname)s {spec['name']}: %(message)s")
    ctx = ServiceContext(spec)
    signal.signal(signal.SIGTERM, lambda *_: ctx.stopping.set())
    signal.signal(signal.SIGINT, lambda *_: ctx.stopping.set())
    die_with_parent()
    try:
        result = load_entry(spec["module_dir"], spec["entry"])(ctx)
    finally:
        ctx.close()
    return int(result or 0)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
