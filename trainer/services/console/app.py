"""The web console's Starlette app, served by the host daemon (docs/host.md lists the API).

Every ``/api/...`` request and the ``/ws`` websocket need the daemon's token, as
``Authorization: Bearer TOKEN`` or as the console's session cookie. The cookie is set by the
one-time URL the ready line names: ``/?token=TOKEN`` sets it (``HttpOnly``,
``SameSite=Strict``) and redirects to ``/``, so the token leaves the address bar and the
history. A token in any other query string is refused. Without a token the answer is 401;
the websocket is accepted and closed at once with code 4401 and a reason, so the page stops
retrying. Only ``/`` and ``/static/...`` (the page itself, which holds no data) are open.

Every request must name the console itself in ``Host`` (``127.0.0.1:PORT``,
``localhost:PORT``, ``[::1]:PORT`` or the address it was reached on), which defeats DNS
rebinding; every state-changing request (``POST``) and the websocket handshake that carries an
``Origin`` must come from ``http://`` one of those hosts, which defeats cross-site requests
(a ``text/plain`` form post, a websocket from another page). Either refusal is a 403 with one
line saying which header and value. A client that is not a browser sends no ``Origin`` and
authenticates with the header.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import secrets
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from starlette.applications import Starlette
from starlette.requests import HTTPConnection, Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from trainer.services.console.metrics_reader import MetricsReader

if TYPE_CHECKING:
    from trainer.services.host_daemon.daemon import HostDaemon

STATIC = Path(__file__).parent / "static"
PUSH_S = 0.5
#: The session cookie the one-time URL sets; its value is derived from the token, never it.
COOKIE = "pinfactory_console"
#: The websocket close code for a missing or wrong token (the page stops retrying on it).
CLOSE_UNAUTHORISED = 4401
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
NO_TOKEN = ("a valid token is required: open the one-time URL `pinfactory host start` "
            "prints (/?token=...) or send Authorization: Bearer TOKEN")
TOKEN_IN_URL = ("the token is not accepted in a URL here (it would stay in logs and history): "
                "send Authorization: Bearer TOKEN, or open /?token=TOKEN once for a cookie")

# a close frame's reason holds at most 123 bytes
WS_REASON = "a valid token is required: open the URL the host's ready line prints"
WS_REASON_URL = "the token is not accepted in a URL: open /?token=TOKEN once for a cookie"


def session_value(token: str) -> str:
    """The cookie's value: an HMAC of the token, so the cookie never holds the token itself."""
    return hmac.new(token.encode(), b"pinfactory console session", hashlib.sha256).hexdigest()


def allowed_hosts(conn: HTTPConnection, extra: tuple[str, ...] = ()) -> set[str]:
    """The ``Host`` values that name this console: loopback names and the address it was
    reached on, each with the port it listens on, and ``extra`` as given."""
    server = conn.scope.get("server") or ("127.0.0.1", 80)
    addr, port = server[0], server[1]
    names = {*LOOPBACK_NAMES, f"[{addr}]" if ":" in str(addr) else str(addr)}
    return {f"{n}:{port}" for n in names} | set(extra)


def origin_problem(conn: HTTPConnection, *, check_origin: bool,
                   extra_hosts: tuple[str, ...] = ()) -> str | None:
    """Why ``conn`` is not from the console's own page (a 403's one line); None when it is."""
    hosts = allowed_hosts(conn, extra_hosts)
    host = conn.headers.get("host", "")
    if host not in hosts:
        return (f"Host {host!r} is not this console ({', '.join(sorted(hosts))}); "
                "a page of another site must not reach it")
    if not check_origin:
        return None
    origin = conn.headers.get("origin")
    if origin is not None and origin not in {f"http://{h}" for h in hosts}:
        return (f"Origin {origin!r} is not this console (http://{host}); "
                "a request from another site's page is refused")
    if conn.headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
        return (f"Sec-Fetch-Site {conn.headers['sec-fetch-site']!r}: a request from another "
                "site's page is refused")
    return None


def create_app(daemon: HostDaemon, extra_hosts: tuple[str, ...] = ()) -> Starlette:
    """The console for ``daemon``: its services, the metrics it sees, the graph page.

    ``extra_hosts`` are further ``Host`` values (``name:port``) to accept, for a console
    reached under a name of its own."""
    reader = MetricsReader(daemon.state_dir / "metrics", daemon.watch)

    def token_problem(conn: HTTPConnection) -> str | None:
        """Why ``conn`` is not authorised (a 401's one line); None when it is."""
        if "token" in conn.query_params:
            return TOKEN_IN_URL
        header = conn.headers.get("authorization", "")
        if header.startswith("Bearer "):
            ok = secrets.compare_digest(header[7:].encode(), daemon.token.encode())
            return None if ok else "the token in the Authorization header is wrong"
        cookie = conn.cookies.get(COOKIE)
        if cookie is not None:
            ok = secrets.compare_digest(cookie.encode(), session_value(daemon.token).encode())
            return None if ok else ("the console's session cookie is stale (the daemon has a "
                                    "new token): open the URL the ready line prints")
        return NO_TOKEN

    def guarded(fn: Callable[[Request], Awaitable[Response]]) -> Callable:
        async def endpoint(request: Request) -> Response:
            problem = origin_problem(request, check_origin=request.method in STATE_CHANGING,
                                     extra_hosts=extra_hosts)
            if problem:
                return JSONResponse({"error": problem}, status_code=403)
            problem = token_problem(request)
            if problem:
                return JSONResponse({"error": problem}, status_code=401)
            try:
                return await fn(request)
            except ValueError as exc:
                return JSONResponse({"error": str(exc)}, status_code=400)
        return endpoint

    async def index(request: Request) -> Response:
        problem = origin_problem(request, check_origin=False, extra_hosts=extra_hosts)
        if problem:
            return JSONResponse({"error": problem}, status_code=403)
        given = request.query_params.get("token")
        if given is not None and secrets.compare_digest(given.encode(), daemon.token.encode()):
            # the one-time URL: a cookie for this origin, and the token out of the address bar
            response = RedirectResponse("/", status_code=303)
            response.set_cookie(COOKIE, session_value(daemon.token), httponly=True,
                                samesite="strict", path="/")
            response.headers["Cache-Control"] = "no-store"
            response.headers["Referrer-Policy"] = "no-referrer"
            return response
        response = FileResponse(STATIC / "index.html")
        response.headers["Referrer-Policy"] = "no-referrer"
        return response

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
        return JSONResponse({"ok": True, **daemon.check_wiring(await _wiring(request))})

    async def deploy(request: Request):
        done = await daemon.deploy(await _wiring(request))
        toml = Path(done["graph_toml"]).read_text() if done["graph_toml"] else ""
        return JSONResponse({"ok": True, **done, "graph_toml_text": toml})

    async def stop_service(request: Request):
        await daemon.stop_service(request.path_params["name"])
        return JSONResponse({"ok": True})

    async def undeploy(request: Request):
        await daemon.undeploy(request.path_params["name"])
        return JSONResponse({"ok": True})

    async def thumbnail(request: Request) -> Response:
        """The latest frame a device captured (its records name the file; see
        `device.metrics.Thumbnail`), or 404 while it has none."""
        path = reader.thumbnails.get(request.path_params["device"])
        if path is None or not path.is_file():
            return JSONResponse({"error": f"no picture from device "
                                          f"{request.path_params['device']!r} yet"},
                                status_code=404)
        response = Response(path.read_bytes(), media_type="image/png")
        response.headers["Cache-Control"] = "no-store"
        return response

    async def live(ws: WebSocket) -> None:
        problem = origin_problem(ws, check_origin=True, extra_hosts=extra_hosts)
        if problem:
            if "websocket.http.response" in ws.scope.get("extensions", {}):
                await ws.send_denial_response(JSONResponse({"error": problem}, status_code=403))
            else:
                await ws.close(code=1008)  # before the upgrade: the server answers HTTP 403
            return
        problem = token_problem(ws)
        if problem:
            # accepted, then closed: a browser sees the code (4401) and the reason, where an
            # HTTP 403 before the upgrade would show it neither
            await ws.accept()
            await ws.close(code=CLOSE_UNAUTHORISED, reason=WS_REASON_URL
                           if problem == TOKEN_IN_URL else WS_REASON)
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
        Route("/api/thumbnail/{device}", guarded(thumbnail)),
        Route("/api/graph/validate", guarded(validate), methods=["POST"]),
        Route("/api/graph/deploy", guarded(deploy), methods=["POST"]),
        Route("/api/deployments/{name}/stop", guarded(undeploy), methods=["POST"]),
        Route("/api/services/{name}/stop", guarded(stop_service), methods=["POST"]),
        WebSocketRoute("/ws", live),
    ])
