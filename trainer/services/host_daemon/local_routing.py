"""Local routing between services: JSON lines over one Unix stream socket.

The host daemon listens on ``STATE/router.sock``. Every message is one JSON object on one
line (UTF-8, ``\\n``-terminated, at most ``MAX_LINE`` bytes)::

    service -> router   {"op": "hello", "service": "cartpole"}             (first line)
    router -> service   {"op": "welcome", "service": "cartpole"}
    service -> router   {"op": "send", "port": "observation", "data": ...}
    router -> service   {"op": "deliver", "port": "observation", "from": "cartpole.observation",
                         "data": ..., "t_ns": 123}

A route connects one service's output port to another's input port (``"cartpole.observation"
-> "graph.observation"``). The router copies each ``send`` to every route from that output,
``t_ns`` being the router's monotonic clock when it forwarded. A message for a service that
is not connected (starting, restarting) waits in a queue of at most ``QUEUE`` messages; past
that the oldest is dropped and counted. ``data`` is any JSON value; the router never reads it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from bridge.secure_files import bind_private_unix

log = logging.getLogger(__name__)
MAX_LINE = 1 << 20
QUEUE = 1000


def encode(message: dict[str, Any]) -> bytes:
    """One message as its line on the wire."""
    line = json.dumps(message, separators=(",", ":")).encode() + b"\n"
    if len(line) > MAX_LINE:
        raise ValueError(f"message of {len(line)} bytes: the limit is {MAX_LINE}")
    return line


def parse_route(text: str) -> tuple[str, str]:
    """``"service.port"`` -> ``("service", "port")``; ValueError naming the text otherwise."""
    service, dot, port = text.partition(".")
    if not dot or not service or not port:
        raise ValueError(f"route end {text!r}: expected 'service.port'")
    return service, port


@dataclass
class RouteStats:
    """What one route carried."""

    forwarded: int = 0
    dropped: int = 0


@dataclass
class _Peer:
    writer: asyncio.StreamWriter | None = None
    backlog: deque = field(default_factory=lambda: deque(maxlen=QUEUE))  # (route, line)


class Router:
    """Forwards ``send`` messages along routes between connected services."""

    def __init__(self) -> None:
        self.routes: dict[tuple[str, str], list[tuple[str, str]]] = {}
        self.stats: dict[str, RouteStats] = {}
        self._peers: dict[str, _Peer] = {}
        self._server: asyncio.AbstractServer | None = None

    def set_routes(self, routes: Iterable[tuple[str, str]]) -> None:
        """Replace the routes with ``(src "svc.out", dst "svc.in")`` pairs."""
        table: dict[tuple[str, str], list[tuple[str, str]]] = {}
        for src, dst in routes:
            table.setdefault(parse_route(src), []).append(parse_route(dst))
        self.routes = table
        self.stats = {f"{s[0]}.{s[1]} -> {d[0]}.{d[1]}": self.stats.get(
            f"{s[0]}.{s[1]} -> {d[0]}.{d[1]}", RouteStats())
            for s, ds in table.items() for d in ds}

    def connected(self) -> list[str]:
        """Services connected now."""
        return sorted(n for n, p in self._peers.items() if p.writer is not None)

    async def start(self, path: str) -> None:
        """Listen on the Unix socket ``path``, mode 0600 from its bind (a service name is
        claimed by connecting, so no other user may connect)."""
        self._server = await asyncio.start_unix_server(self._client, limit=MAX_LINE,
                                                       sock=bind_private_unix(path))

    async def close(self) -> None:
        """Stop listening and close every connection."""
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2)
        for peer in self._peers.values():
            if peer.writer is not None:
                peer.writer.close()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        name = None
        try:
            hello = json.loads(await reader.readline() or b"null")
            if not (isinstance(hello, dict) and hello.get("op") == "hello"
                    and isinstance(hello.get("service"), str)):
                writer.write(encode({"op": "error", "message": "first line must be hello"}))
                return
            name = hello["service"]
            peer = self._peers.setdefault(name, _Peer())
            if peer.writer is not None:
                peer.writer.close()
            peer.writer = writer
            writer.write(encode({"op": "welcome", "service": name}))
            while peer.backlog:
                key, queued = peer.backlog.popleft()
                writer.write(queued)
                if key in self.stats:
                    self.stats[key].forwarded += 1
            while line := await reader.readline():
                msg = json.loads(line)
                if isinstance(msg, dict) and msg.get("op") == "send":
                    self._forward(name, str(msg.get("port")), msg.get("data"))
        except (ConnectionError, json.JSONDecodeError, ValueError, asyncio.LimitOverrunError) \
                as exc:
            log.warning("router: %s: %s", name or "a client", exc)
        finally:
            if name is not None and self._peers.get(name) and self._peers[name].writer is writer:
                self._peers[name].writer = None
            writer.close()

    def _forward(self, service: str, port: str, data: Any) -> None:
        for dst, dst_port in self.routes.get((service, port), ()):
            line = encode({"op": "deliver", "port": dst_port, "from": f"{service}.{port}",
                           "data": data, "t_ns": time.monotonic_ns()})
            key = f"{service}.{port} -> {dst}.{dst_port}"
            peer = self._peers.setdefault(dst, _Peer())
            if peer.writer is not None and not peer.writer.is_closing():
                peer.writer.write(line)
                self.stats[key].forwarded += 1
                continue
            if len(peer.backlog) == QUEUE:
                oldest = peer.backlog[0][0]
                if oldest in self.stats:
                    self.stats[oldest].dropped += 1
            peer.backlog.append((key, line))


@dataclass
class Message:
    """One delivered message: the input port, where it came from, its data."""

    port: str
    source: str
    data: Any
    t_ns: int


class RouterClient:
    """A service's connection to the router (blocking; a reader thread fills ``recv``)."""

    def __init__(self, path: str, service: str, timeout_s: float = 10.0) -> None:
        self.service = service
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout_s)
        self._sock.connect(path)
        self._file = self._sock.makefile("rb")
        self._lock = threading.Lock()
        self._sock.sendall(encode({"op": "hello", "service": service}))
        welcome = json.loads(self._file.readline() or b"null")
        if not isinstance(welcome, dict) or welcome.get("op") != "welcome":
            raise ConnectionError(f"router at {path} refused {service!r}: {welcome}")
        self._sock.settimeout(None)
        self._inbox: queue.Queue[Message | None] = queue.Queue()
        self._thread = threading.Thread(target=self._read, daemon=True, name="router-read")
        self._thread.start()

    def _read(self) -> None:
        try:
            for line in self._file:
                msg = json.loads(line)
                if msg.get("op") == "deliver":
                    self._inbox.put(Message(msg["port"], msg["from"], msg.get("data"),
                                            int(msg["t_ns"])))
        except (OSError, ValueError):
            pass
        self._inbox.put(None)

    def send(self, port: str, data: Any) -> None:
        """Send ``data`` on the output ``port``."""
        with self._lock:
            self._sock.sendall(encode({"op": "send", "port": port, "data": data}))

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next delivered message, or None after ``timeout`` s; ConnectionError once the
        router has closed the connection."""
        try:
            msg = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        if msg is None:
            self._inbox.put(None)
            raise ConnectionError("the router closed the connection")
        return msg

    def close(self) -> None:
        """Close the connection."""
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
