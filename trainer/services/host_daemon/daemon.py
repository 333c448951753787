"""The host daemon: ``python -m trainer.services.host_daemon.daemon STATE_DIR [options]``.

One asyncio process holds the router (``STATE/router.sock``), the supervisor, the control
socket (``STATE/control.sock``) and the web console. When all listen it writes
``STATE/ready.json`` and prints the same record as one line::

    {"event": "ready", "pid": 1234, "console": "http://127.0.0.1:8765/", "token": "...",
     "control": "STATE/control.sock", "state_dir": "STATE"}

less the token: the printed line goes to ``STATE/host.log``, and no secret goes to a log
(``ready.json`` is 0600 from its creation and the only place the token is written).
The state directory is created 0700 and refused when another user owns it or may read or
change it; both sockets are bound 0600 (docs/security.md, "State and secrets").

The control socket takes one JSON request a line and answers one JSON line:
``{"op": "status"}``, ``{"op": "deploy", "wiring": {...}}``, ``{"op": "start", "name": N,
"module": M, "params": {...}}``, ``{"op": "stop_service", "name": N}`` and ``{"op": "stop"}``
(stops every service, then the daemon). A reply is ``{"ok": true, ...}`` or ``{"ok": false,
"error": "one line"}``. The socket file is the access check (mode 0600); the console needs the
token.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import secrets
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bridge.secure_files import bind_private_unix, ensure_private_dir, write_private
from trainer.services.host_daemon.local_routing import Router
from trainer.services.host_daemon.module_packages import (
    ModuleInfo,
    ParamRoots,
    check_params,
    library,
)
from trainer.services.host_daemon.supervisor import Supervisor
from trainer.services.host_daemon.wiring import check_service_name, plan

log = logging.getLogger(__name__)
ERROR_PREFIX = "host daemon: error: "


class HostDaemon:
    """Router, supervisor, control socket and console of one machine."""

    def __init__(self, state_dir: Path, *, module_dirs: list[str] | None = None,
                 watch: list[str] | None = None, host: str = "127.0.0.1", port: int = 8765,
                 token: str | None = None, console: bool = True, max_restarts: int = 5,
                 backoff_s: float = 0.5) -> None:
        self.state_dir = ensure_private_dir(state_dir)
        self.module_dirs = list(module_dirs or [])
        self.modules: dict[str, ModuleInfo] = library(*self.module_dirs)
        self.watch = [str(Path(w).resolve()) for w in watch or []]
        self.roots = ParamRoots.of(self.state_dir, self.watch)  # what path params may name
        self.host, self.port = host, port
        self.token = token or secrets.token_urlsafe(24)
        self.console = console
        self.router = Router()
        self.router_path = str(self.state_dir / "router.sock")
        self.control_path = str(self.state_dir / "control.sock")
        self.supervisor = Supervisor(self.state_dir, self.router_path, max_restarts=max_restarts,
                                     backoff_s=backoff_s)
        self.deployments: dict[str, dict[str, Any]] = {}
        self.extra_routes: list[tuple[str, str]] = []
        self._stopped = asyncio.Event()
        self.started = time.time()

    # --- state changes (the control socket and the console call these) -------------------
    async def deploy(self, wiring: dict[str, Any]) -> dict[str, Any]:
        """Check a wiring, stop an earlier deployment of its name, start its services."""
        name = wiring.get("name") or "graph"
        p = plan(wiring, self.modules, self.state_dir / "deploy" / str(name), self.roots)
        await self.undeploy(p.name)
        self.deployments[p.name] = {"services": [s[0] for s in p.services],
                                    "routes": p.routes, "wiring": wiring,
                                    "graph_toml": str(p.graph_toml) if p.graph_toml else None,
                                    "root": p.root}
        self._apply_routes()
        for service, module, params in p.services:
            self.supervisor.start(service, module, params)
        return {"deployed": p.name, **self.deployments[p.name]}

    def check_wiring(self, wiring: dict[str, Any]) -> dict[str, Any]:
        """What deploying ``wiring`` would start, planned in a scratch directory and started
        never (the console's "validate"): its root, graph TOML, services and routes."""
        with tempfile.TemporaryDirectory() as tmp:
            p = plan(wiring, self.modules, Path(tmp), self.roots)
            toml = p.graph_toml.read_text() if p.graph_toml else ""
        return {"root": p.root, "graph_toml": toml,
                "services": [[n, m.name] for n, m, _ in p.services], "routes": p.routes}

    async def stop_service(self, name: str) -> None:
        """Stop one service (its supervisor gives it its grace period)."""
        await self.supervisor.stop(name)

    async def undeploy(self, name: str) -> None:
        """Stop the services of deployment ``name`` (nothing if there is none)."""
        old = self.deployments.pop(name, None)
        if old:
            await asyncio.gather(*(self.supervisor.stop(s) for s in old["services"]
                                   if s in self.supervisor.services))
            self._apply_routes()

    def start_service(self, name: str, module: str, params: dict[str, Any] | None) -> None:
        """Start one service of a library module outside any deployment."""
        info = self.modules.get(module)
        if info is None:
            raise ValueError(f"module = {module!r}: not in the module library "
                             f"({', '.join(sorted(self.modules))})")
        params = check_params(info, params, self.roots)  # declared parameters only
        self.supervisor.start(check_service_name(name), info, params)

    def _apply_routes(self) -> None:
        routes = [r for d in self.deployments.values() for r in d["routes"]]
        self.router.set_routes([*routes, *self.extra_routes])

    def status(self) -> dict[str, Any]:
        """Services, routes and deployments now."""
        return {"pid": os.getpid(), "uptime_s": round(time.time() - self.started, 1),
                "services": self.supervisor.status(), "connected": self.router.connected(),
                "routes": {k: vars(v) for k, v in self.router.stats.items()},
                "deployments": {k: {kk: v[kk] for kk in ("services", "graph_toml", "root")}
                                for k, v in self.deployments.items()}}

    def request_stop(self) -> None:
        """Stop the daemon (services first) from any task or signal handler."""
        self._stopped.set()

    # --- the control socket ----------------------------------------------------------------
    async def _control(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while line := await reader.readline():
                reply = await self._handle(line)
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except ConnectionError:
            pass
        finally:
            writer.close()

    async def _handle(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "status":
                return {"ok": True, **self.status()}
            if op == "deploy":
                return {"ok": True, **await self.deploy(req.get("wiring") or {})}
            if op == "start":
                self.start_service(req["name"], req["module"], req.get("params"))
                return {"ok": True}
            if op == "stop_service":
                await self.stop_service(req["name"])
                return {"ok": True}
            if op == "routes":
                self.extra_routes = [tuple(r) for r in req.get("routes", [])]
                self._apply_routes()
                return {"ok": True}
            if op == "stop":
                self.request_stop()
                return {"ok": True, "stopping": True}
            return {"ok": False, "error": f"op = {op!r}: not one of status, deploy, start, "
                                          "stop_service, routes, stop"}
        except (ValueError, KeyError, TypeError, OSError) as exc:
            return {"ok": False, "error": str(exc) or type(exc).__name__}

    # --- running -------------------------------------------------------------------------------
    async def run(self, initial: dict[str, Any] | None = None) -> None:
        """Listen, announce ready, run until stopped, then stop every service."""
        for path in (self.router_path, self.control_path):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
        await self.router.start(self.router_path)
        control = await asyncio.start_unix_server(self._control,
                                                  sock=bind_private_unix(self.control_path))
        server = None
        serve_task = None
        try:
            if self.console:
                server, serve_task = await self._start_console()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop)
            if initial:
                await self.deploy(initial)
            self._announce()
            await self._stopped.wait()
        finally:
            await self.supervisor.stop_all()
            control.close()
            await self.router.close()
            if server is not None:
                server.should_exit = True
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(serve_task, 5)
            for path in (self.router_path, self.control_path, self.state_dir / "ready.json"):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)

    async def _start_console(self) -> tuple[Any, asyncio.Task]:
        import uvicorn

        from trainer.services.console.app import create_app

        config = uvicorn.Config(create_app(self), host=self.host, port=self.port,
                                log_level="warning", lifespan="off")
        server = uvicorn.Server(config)
        server.install_signal_handlers = lambda: None  # type: ignore[method-assign]
        task = asyncio.get_running_loop().create_task(server.serve())
        for _ in range(200):
            if server.started:
                break
            if task.done():
                task.result()  # a bind error surfaces here
                raise OSError(f"the console did not start on {self.host}:{self.port}")
            await asyncio.sleep(0.05)
        self.port = server.servers[0].sockets[0].getsockname()[1]
        return server, task

    def _announce(self) -> None:
        record = {"event": "ready", "pid": os.getpid(),
                  "console": f"http://{self.host}:{self.port}/" if self.console else None,
                  "token": self.token, "control": self.control_path,
                  "state_dir": str(self.state_dir)}
        write_private(self.state_dir / "ready.json", json.dumps(record), overwrite=True)
        shown = {k: v for k, v in record.items() if k != "token"}
        print(json.dumps({**shown, "token_file": str(self.state_dir / "ready.json")}),
              flush=True)


def build_parser() -> argparse.ArgumentParser:
    """The daemon's options (``pinfactory host start`` passes them on)."""
    p = argparse.ArgumentParser(prog="python -m trainer.services.host_daemon.daemon")
    p.add_argument("state_dir")
    p.add_argument("--modules", action="append", default=[])
    p.add_argument("--watch", action="append", default=[])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--no-console", action="store_true")
    p.add_argument("--deploy")
    p.add_argument("--max-restarts", type=int, default=5)
    p.add_argument("--backoff-s", type=float, default=0.5)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the daemon in this process until SIGTERM or a control ``stop``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                                                   "%(message)s")
    state = Path(args.state_dir)

    async def go() -> None:
        initial = json.loads(Path(args.deploy).read_text()) if args.deploy else None
        daemon = HostDaemon(state, module_dirs=args.modules, watch=args.watch, host=args.host,
                            port=args.port, console=not args.no_console,
                            max_restarts=args.max_restarts, backoff_s=args.backoff_s)
        await daemon.run(initial)

    try:
        asyncio.run(go())
    except (ValueError, OSError) as exc:
        if isinstance(exc, OSError) and exc.filename and exc.strerror:
            exc = f"{exc.filename}: {exc.strerror}"
        print(f"{ERROR_PREFIX}{exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
