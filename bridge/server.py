"""Stream servers (TCP and Unix domain sockets, optionally TLS) for bridge sessions."""

from __future__ import annotations

import asyncio
import os
import ssl
import stat
import time
from collections.abc import Callable, Coroutine, Mapping
from pathlib import Path
from typing import Any

from ._net import peer_name, set_nodelay
from .errors import ErrorCode, ProtocolError
from .framing import StreamDecoder
from .limits import source_address
from .session import (
    DEFAULT_OPTIONS,
    ActionHandler,
    ServerOptions,
    ServerSession,
    handshake_guards,
)

LINGER_SECONDS = 1.0
"""How long a closing connection keeps draining the peer before it is dropped."""


class Server:
    """A listening bridge server; ``close`` stops accepting and ends every session."""

    def __init__(
        self, handler: ActionHandler, keys: Mapping[str, bytes] | None, options: ServerOptions
    ) -> None:
        self.options = options
        self._handler = handler
        self._authenticator, self.limiter = handshake_guards(keys, options, "bridge server")
        """`limiter` counts the sessions that have not authenticated yet (``bridge.limits``)."""
        self._sessions: set[ServerSession] = set()
        self._listener: asyncio.AbstractServer | None = None
        self._unix_path: Path | None = None

    @property
    def address(self) -> Any:
        """The bound address: ``(host, port)`` for TCP, the socket path for Unix."""
        assert self._listener is not None
        return self._listener.sockets[0].getsockname()

    @property
    def port(self) -> int:
        """The bound TCP port (useful after binding port 0)."""
        return self.address[1]

    @property
    def sessions(self) -> frozenset[ServerSession]:
        """The sessions currently connected."""
        return frozenset(self._sessions)

    def close(self) -> None:
        """Stop listening and say BYE to every connected peer."""
        if self._listener is not None:
            self._listener.close()
        for session in list(self._sessions):
            session.close("server shutting down")
        if self._unix_path is not None and _is_socket(self._unix_path):
            os.unlink(self._unix_path)
            self._unix_path = None

    async def wait_closed(self) -> None:
        """Wait until the listener has stopped."""
        if self._listener is not None:
            await self._listener.wait_closed()

    async def __aenter__(self) -> Server:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()
        await self.wait_closed()

    def _new_protocol(self) -> _StreamServerProtocol:
        return _StreamServerProtocol(self)

    def _open_session(self, protocol: _StreamServerProtocol, peer: str) -> ServerSession | None:
        """A session for a new connection, or None when the limits refuse it."""
        transport = protocol.transport
        source = source_address(
            transport.get_extra_info("peername"), transport.get_extra_info("socket")
        )
        ticket = self.limiter.admit(source, protocol.evict)
        if ticket is None:
            return None
        limiter = self.limiter
        session = ServerSession(
            peer=peer,
            handler=self._handler,
            authenticator=self._authenticator,
            options=self.options,
            write=transport.write,
            close_transport=protocol.close_gracefully,
            set_paused=protocol.set_handler_backlog,
            source=source,
            on_handshake_over=lambda: limiter.release(ticket),
        )
        self._sessions.add(session)
        return session

    def _forget(self, session: ServerSession) -> None:
        if session in self._sessions:
            self._sessions.discard(session)
            if self.options.on_session_closed is not None:
                self.options.on_session_closed(session)


class _StreamServerProtocol(asyncio.Protocol):
    def __init__(self, server: Server) -> None:
        self._server = server
        options = server.options
        self._decoder = StreamDecoder(options.max_payload)
        # Until ACCEPT only HELLOs are legal, so a small limit keeps unauthenticated peers
        # from making the server buffer large payloads.
        self._full_limit = options.handshake_payload_limit == options.max_payload
        if not self._full_limit:
            self._decoder.set_limit(options.max_handshake_payload, "max_handshake_payload")
        self._pause_reasons: set[str] = set()
        self._lingering = False
        self._linger_timer: asyncio.TimerHandle | None = None
        self._stall_timer: asyncio.TimerHandle | None = None
        self._last_byte_ns = 0
        self.transport: asyncio.Transport
        self._session: ServerSession
        self._refused = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        set_nodelay(transport)
        peer = peer_name(transport.get_extra_info("peername"))
        session = self._server._open_session(self, peer)
        if session is None:
            # Refused by the unauthenticated-session limits: give the descriptor back now,
            # without a reply or a linger.
            self._refused = True
            transport.abort()
            return
        self._session = session

    def evict(self) -> None:
        """Drop this still-unauthenticated connection at once (the global limit needs room)."""
        self._refused = True
        self._session.connection_lost()
        self.transport.abort()

    def data_received(self, data: bytes) -> None:
        if self._lingering or self._refused:
            return
        t_recv_ns = time.monotonic_ns()
        session = self._session
        try:
            packets = self._decoder.feed(data)
        except ProtocolError as exc:
            session.fail(exc.code, str(exc))
            return
        for packet in packets:
            session.handle(packet, t_recv_ns)
            if session.closed:
                return
        if not self._full_limit and session.authenticated:
            self._full_limit = True
            self._decoder.set_limit(self._server.options.max_payload)
        if self._decoder.pending:
            self._last_byte_ns = t_recv_ns
            timeout = self._server.options.packet_timeout
            if self._stall_timer is None and timeout is not None:
                loop = asyncio.get_running_loop()
                self._stall_timer = loop.call_later(timeout, self._stall_check)

    def _stall_check(self) -> None:
        # One timer per stall, re-armed for the remainder instead of reset on every chunk.
        self._stall_timer = None
        pending = self._decoder.pending
        if not pending or self._lingering or self._session.closed:
            return
        timeout = self._server.options.packet_timeout
        assert timeout is not None
        stalled = (time.monotonic_ns() - self._last_byte_ns) / 1e9
        if stalled >= timeout:
            self._session.fail(
                ErrorCode.TIMEOUT,
                f"partial packet ({pending} bytes) stalled {stalled:.1f} s, "
                f"exceeds packet_timeout {timeout} s",
            )
        else:
            loop = asyncio.get_running_loop()
            self._stall_timer = loop.call_later(timeout - stalled, self._stall_check)

    def eof_received(self) -> bool:
        pending = self._decoder.pending
        if pending and not self._lingering and not self._refused:
            self._session.fail(
                ErrorCode.MALFORMED, f"stream ended inside a packet after {pending} bytes of it"
            )
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        for timer in (self._linger_timer, self._stall_timer):
            if timer is not None:
                timer.cancel()
        if not hasattr(self, "_session"):
            return  # refused before it had a session
        self._session.connection_lost()
        self._server._forget(self._session)

    def pause_writing(self) -> None:
        self._set_paused("peer not reading", True)

    def resume_writing(self) -> None:
        self._set_paused("peer not reading", False)

    def set_handler_backlog(self, paused: bool) -> None:
        self._set_paused("handler backlog", paused)

    def _set_paused(self, reason: str, paused: bool) -> None:
        was_paused = bool(self._pause_reasons)
        if paused:
            self._pause_reasons.add(reason)
        else:
            self._pause_reasons.discard(reason)
        if self._lingering or self._refused or self.transport.is_closing():
            return
        if self._pause_reasons and not was_paused:
            self.transport.pause_reading()
        elif was_paused and not self._pause_reasons:
            self.transport.resume_reading()

    def close_gracefully(self) -> None:
        """Half-close, then drain the peer until its EOF or LINGER_SECONDS.

        Closing a socket that still has unread input makes the kernel reset the
        connection, which can discard the ERROR packet just written. Draining first
        lets the peer read why it was dropped.
        """
        transport = self.transport
        if transport.is_closing():
            return
        if not transport.can_write_eof():
            transport.close()
            return
        self._lingering = True
        transport.resume_reading()
        transport.write_eof()
        loop = asyncio.get_running_loop()
        self._linger_timer = loop.call_later(LINGER_SECONDS, transport.close)


async def _start(
    handler: ActionHandler,
    keys: Mapping[str, bytes] | None,
    options: ServerOptions,
    listen: Callable[[Callable[[], asyncio.Protocol]], Coroutine[Any, Any, asyncio.AbstractServer]],
) -> Server:
    server = Server(handler, keys, options)
    server._listener = await listen(server._new_protocol)
    return server


async def serve_tcp(
    host: str | None,
    port: int,
    handler: ActionHandler,
    *,
    keys: Mapping[str, bytes] | None,
    options: ServerOptions = DEFAULT_OPTIONS,
    ssl_context: ssl.SSLContext | None = None,
) -> Server:
    """Listen for bridge clients on TCP (port 0 picks a free port; see ``Server.port``).

    ``handler(session, data)`` answers each DATA packet with an action value. ``keys``
    maps device ids to keys (a KeyStore); ``None`` accepts any device without a
    challenge. ``ssl_context`` (a server-side context) turns on TLS.
    """
    loop = asyncio.get_running_loop()
    return await _start(
        handler,
        keys,
        options,
        lambda factory: loop.create_server(
            factory, host, port, ssl=ssl_context, **_tls_timeout(ssl_context, options)
        ),
    )


async def serve_unix(
    path: str | os.PathLike[str],
    handler: ActionHandler,
    *,
    keys: Mapping[str, bytes] | None,
    options: ServerOptions = DEFAULT_OPTIONS,
    ssl_context: ssl.SSLContext | None = None,
) -> Server:
    """Listen for bridge clients on a Unix domain socket at ``path``; see ``serve_tcp``.

    A stale socket file at ``path`` is replaced; ``Server.close`` removes it.
    """
    path = Path(path)
    if _is_socket(path):
        path.unlink()
    loop = asyncio.get_running_loop()
    server = await _start(
        handler,
        keys,
        options,
        lambda factory: loop.create_unix_server(
            factory, str(path), ssl=ssl_context, **_tls_timeout(ssl_context, options)
        ),
    )
    server._unix_path = path
    return server


def _tls_timeout(ssl_context: ssl.SSLContext | None, options: ServerOptions) -> dict[str, Any]:
    """A TLS handshake (before any session exists) gets no longer than the HELLO handshake."""
    return {"ssl_handshake_timeout": options.handshake_timeout} if ssl_context else {}


def _is_socket(path: Path) -> bool:
    try:
        return stat.S_ISSOCK(path.stat().st_mode)
    except FileNotFoundError:
        return False
