"""The web console's Starlette app, served by the host daemon (docs/host.md lists the API).

Every ``/api/...`` request and the ``/ws`` websocket need the daemon's token, as
``Authorization: Bearer TOKEN`` or ``?token=TOKEN``; without it the answer is 401 (the
websocket closes with code 4401). Only ``/`` and ``/static/...`` (the page itself, which
holds no data) are open.
"""

from __future__ import annotations

import asyncio
import contextlib
import secrets
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from trainer.console.metrics import MetricsReader
from trainer.host.wiring import plan

if TYPE_CHECKING:
    from trainer.host.daemon import HostDaemon

STATIC = Path(__file__).parent / "static"
PUSH_S = 0.5


def create_app(daemon: HostDaemon) -> Starlette:
    """The console for ``daemon``: its services, the metrics it sees, the graph page."""
    reader = MetricsReader(daemon.state_dir / "metrics", daemon.watch)

    def authorised(conn: Request | WebSocket) -> bool:
        given = conn.query_params.get("token", "")
        header = conn.headers.get("authorization", "")
        if header.startswith("Bearer "):
            given = header[7:]
        return secrets.compare_digest(given.encode(), daemon.token.encode())

    def guarded(fn):
        async def endpoint(request: Request):
            if not authorised(request):
                return JSONResponse({"error": "a valid token is required (the host's ready "
                                              "line prints it)"}, status_code=401)
            try:
                return await fn(request)
            except ValueError as exc:
                return JSONResponse({"error": str(exc)}, status_code=400)
        return endpoint

    async def index(request: Request):
        return FileResponse(STATIC / "index.html")

    async def status(request: Request):
        return JSONResponse(daemon.status())

    async def modules(request: Request):
        return JSONResponse([m.as_json() for m in daemon.modules.values()])

    async def metrics(request: Request):
        reader.poll()
        return JSONResponse(reader.snapshot())

    async def training(request: Request):
        return JSONResponse(await asyncio.to_thread(reader.training))

    async def _wiring(request: Request) -> dict[str, Any]:
        try:
            body = await request.json()
        except ValueError:
            raise ValueError("the request body must be a JSON wiring") from None
        if not isinstance(body, dict):
            raise ValueError("the request body must be a JSON object (a wiring)")
        return body

    async def validate(request: Request):
        wiring = await _wiring(request)
        with tempfile.TemporaryDirectory() as tmp:
            p = plan(wiring, daemon.modules, Path(tmp), daemon.roots)
            toml = p.graph_toml.read_text() if p.graph_toml else ""
        return JSONResponse({"ok": True, "root": p.root, "graph_toml": toml,
                             "services": [[n, m.name] for n, m, _ in p.services],
                             "routes": p.routes})

    async def deploy(request: Request):
        done = await daemon.deploy(await _wiring(request))
        toml = Path(done["graph_toml"]).read_text() if done["graph_toml"] else ""
        return JSONResponse({"ok": True, **done, "graph_toml_text": toml})

    async def stop_service(request: Request):
        await daemon.supervisor.stop(request.path_params["name"])
        return JSONResponse({"ok": True})

    async def undeploy(request: Request):
        await daemon.undeploy(request.path_params["name"])
        return JSONResponse({"ok": True})

    async def live(ws: WebSocket):
        if not authorised(ws):
            await ws.close(code=4401)
            return
        await ws.accept()
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            while True:
                reader.poll()
                await ws.send_json({"status": daemon.status(), "metrics": reader.snapshot()})
                await asyncio.sleep(PUSH_S)

    return Starlette(routes=[
        Route("/", index),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
        Route("/api/status", guarded(status)),
        Route("/api/modules", guarded(modules)),
        Route("/api/metrics", guarded(metrics)),
        Route("/api/training", guarded(training)),
        Route("/api/graph/validate", guarded(validate), methods=["POST"]),
        Route("/api/graph/deploy", guarded(deploy), methods=["POST"]),
        Route("/api/deployments/{name}/stop", guarded(undeploy), methods=["POST"]),
        Route("/api/services/{name}/stop", guarded(stop_service), methods=["POST"]),
        WebSocketRoute("/ws", live),
    ])
