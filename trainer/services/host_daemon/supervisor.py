"""One process per service, restarted on failure with bounded exponential backoff.

A service whose process exits non-zero (or is killed) is started again after
``backoff_s * 2**n`` seconds (``n`` failures in a row, at most ``max_backoff_s``); after
``max_restarts`` restarts it stays ``failed``. One that ran ``healthy_s`` before failing
starts its backoff over. Exit status 0 is a finished service (``exited``), not restarted.
Every service runs in a session of its own, so stopping it signals its whole process group
(a policy server it started included): SIGTERM, then SIGKILL after ``grace_s``. Standard
output and error go to ``STATE/logs/NAME.log``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.services.host_daemon.module_packages import ModuleInfo

STATES = ("starting", "running", "backoff", "exited", "failed", "stopped")


@dataclass
class Service:
    """One service instance and what the supervisor knows of it."""

    name: str
    module: ModuleInfo
    params: dict[str, Any] = field(default_factory=dict)
    state: str = "starting"
    pid: int | None = None
    restarts: int = 0
    last_exit: int | None = None
    started_at: float | None = None
    log: Path | None = None
    metrics: Path | None = None
    _stop: asyncio.Event = field(default_factory=asyncio.Event)
    _task: asyncio.Task | None = None
    _proc: asyncio.subprocess.Process | None = None

    def status(self) -> dict[str, Any]:
        """A JSON-ready line of ``host status``."""
        return {"name": self.name, "module": self.module.name, "kind": self.module.kind,
                "state": self.state, "pid": self.pid, "restarts": self.restarts,
                "last_exit": self.last_exit, "log": str(self.log), "metrics": str(self.metrics),
                "inputs": list(self.module.inputs), "outputs": list(self.module.outputs),
                "resources": self.module.resources,
                "uptime_s": None if self.started_at is None or self.pid is None
                else round(time.time() - self.started_at, 1)}


class Supervisor:
    """Starts, restarts and stops services' processes."""

    def __init__(self, state_dir: Path, router_path: str | None, *, max_restarts: int = 5,
                 backoff_s: float = 0.5, max_backoff_s: float = 10.0, healthy_s: float = 30.0,
                 grace_s: float = 5.0) -> None:
        self.state_dir = state_dir
        self.router_path = router_path
        self.max_restarts = max_restarts
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.healthy_s = healthy_s
        self.grace_s = grace_s
        self.services: dict[str, Service] = {}
        for sub in ("logs", "metrics", "services"):
            (state_dir / sub).mkdir(mode=0o700, parents=True, exist_ok=True)

    def start(self, name: str, module: ModuleInfo, params: dict[str, Any] | None = None) -> Service:
        """Start a service instance ``name`` of ``module``; ValueError if the name is taken."""
        old = self.services.get(name)
        if old is not None and old.state not in ("exited", "failed", "stopped"):
            raise ValueError(f"service {name!r} is already running (pid {old.pid})")
        svc = Service(name, module, {**module.params, **(params or {})},
                      log=self.state_dir / "logs" / f"{name}.log",
                      metrics=self.state_dir / "metrics" / f"{name}.jsonl")
        spec = {"name": name, "module": module.name, "module_dir": str(module.path),
                "entry": module.entry, "params": svc.params, "state_dir": str(self.state_dir),
                "router": self.router_path, "metrics": str(svc.metrics)}
        spec_path = self.state_dir / "services" / f"{name}.json"
        spec_path.write_text(json.dumps(spec, indent=1))
        self.services[name] = svc
        svc._task = asyncio.get_running_loop().create_task(self._supervise(svc, spec_path))
        return svc

    async def _supervise(self, svc: Service, spec_path: Path) -> None:
        failures = 0
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        while not svc._stop.is_set():
            svc.state = "starting"
            with open(svc.log, "ab") as log:  # type: ignore[arg-type]
                log.write(f"--- start {time.strftime('%H:%M:%S')} (restarts "
                          f"{svc.restarts})\n".encode())
                log.flush()
                svc._proc = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "trainer.services.host_daemon.service_context",
                    str(spec_path), stdin=asyncio.subprocess.DEVNULL, stdout=log, stderr=log,
                    start_new_session=True, env=env)
            svc.pid, svc.started_at, svc.state = svc._proc.pid, time.time(), "running"
            code = await svc._proc.wait()
            _kill_group(svc.pid, signal.SIGKILL)  # whatever it started goes with it
            svc.last_exit, svc.pid = code, None
            if svc._stop.is_set():
                break
            if code == 0:
                svc.state = "exited"
                return
            if time.time() - svc.started_at >= self.healthy_s:
                failures = 0
            if svc.restarts >= self.max_restarts:
                svc.state = "failed"
                return
            svc.state = "backoff"
            delay = min(self.backoff_s * 2 ** failures, self.max_backoff_s)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(svc._stop.wait(), delay)
            if svc._stop.is_set():
                break
            failures += 1
            svc.restarts += 1
        svc.state = "stopped"

    async def stop(self, name: str) -> None:
        """Stop one service: SIGTERM to its group, SIGKILL after ``grace_s``."""
        svc = self.services.get(name)
        if svc is None:
            raise ValueError(f"service {name!r} is unknown (services: "
                             f"{', '.join(self.services) or 'none'})")
        svc._stop.set()
        proc = svc._proc
        if proc is not None and proc.returncode is None:
            _kill_group(proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), self.grace_s)
            except asyncio.TimeoutError:
                _kill_group(proc.pid, signal.SIGKILL)
                await proc.wait()
        if svc._task is not None:
            await svc._task
        svc.state = "stopped"

    async def stop_all(self) -> None:
        """Stop every service (in parallel)."""
        await asyncio.gather(*(self.stop(n) for n in list(self.services)))

    def status(self) -> list[dict[str, Any]]:
        """Every service's status line, in start order."""
        return [s.status() for s in self.services.values()]


def _kill_group(pgid: int | None, sig: int) -> None:
    if pgid is None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)
