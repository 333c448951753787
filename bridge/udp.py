"""UDP transport: one packet per datagram, for streams that tolerate loss.

The handshake runs over the same socket. The server keys sessions by the peer's address
(host, port); a CLIENT_HELLO from an address always starts a fresh handshake for it, and
the client retransmits CLIENT_HELLO when a reply is lost. A peer that misbehaves gets an
ERROR datagram and its session is dropped; other addresses are unaffected. DATA arriving
while a peer already has ``max_inflight`` handler calls outstanding is dropped.

A UDP source address can be forged, so the server never sends an address that has not
authenticated more bytes than the datagram it is answering (no amplification): a keyed
server answers only a CLIENT_HELLO padded to the size of its CHALLENGE
(``HELLO_PADDING`` bytes of token, which ``connect_udp`` sends), an ERROR's message is cut
to fit, and nothing is sent unprompted (no handshake-timeout ERROR, no BYE) before ACCEPT.
Unauthenticated sessions are capped per source address and in all (``bridge.limits``).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, cast

from ._net import peer_name
from .auth import NONCE_SIZE
from .client import Connection, open_authenticated
from .errors import ErrorCode, ProtocolError
from .framing import decode_datagram
from .limits import source_address
from .packets import (
    HEADER_SIZE,
    BundleClaim,
    Data,
    Error,
    Hello,
    HelloStage,
    PacketType,
    encode,
)
from .session import ActionHandler, ServerOptions, ServerSession, handshake_guards

logger = logging.getLogger(__name__)

MAX_DATAGRAM_PAYLOAD = 65507 - HEADER_SIZE
"""Largest payload that fits one IPv4 UDP datagram."""

DEFAULT_UDP_OPTIONS = ServerOptions(max_payload=MAX_DATAGRAM_PAYLOAD, idle_timeout=60.0)
"""UDP has no connection to lose, so idle sessions expire after a minute by default."""

HELLO_PADDING = NONCE_SIZE
"""Token bytes (zeros) a CLIENT_HELLO carries over UDP: it is then exactly as long as the
CHALLENGE that answers it."""
ERROR_HEAD_SIZE = HEADER_SIZE + 2
"""The smallest ERROR datagram (no message): a shorter datagram gets no answer at all."""

Address = Any


def challenge_size(device_id: str) -> int:
    """Bytes of the CHALLENGE datagram answering a CLIENT_HELLO for ``device_id``."""
    return HEADER_SIZE + 4 + len(device_id.encode()) + 1 + NONCE_SIZE


def fit_reply(data: bytes | bytearray, budget: int) -> bytes | bytearray | None:
    """``data`` if it fits ``budget`` bytes; an ERROR with its message cut to fit; else None."""
    if len(data) <= budget:
        return data
    if budget < ERROR_HEAD_SIZE or data[0] != PacketType.ERROR:
        return None
    code = int.from_bytes(data[HEADER_SIZE:ERROR_HEAD_SIZE], "big")
    message = bytes(data[ERROR_HEAD_SIZE:budget]).decode("utf-8", "ignore")
    return encode(Error(code, message))


class UdpServer:
    """A bound UDP endpoint serving one session per peer address."""

    def __init__(
        self, handler: ActionHandler, keys: Mapping[str, bytes] | None, options: ServerOptions
    ) -> None:
        if options.max_payload > MAX_DATAGRAM_PAYLOAD:
            options = replace(options, max_payload=MAX_DATAGRAM_PAYLOAD)
        self.options = options
        self._handler = handler
        self._authenticator, self.limiter = handshake_guards(keys, options, "UDP bridge server")
        """`limiter` counts the sessions that have not authenticated yet (``bridge.limits``)."""
        self._sessions: dict[Address, ServerSession] = {}
        # (address, bytes left) while a datagram from an unauthenticated address is handled
        self._budget: tuple[Address, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    @property
    def address(self) -> Any:
        """The bound ``(host, port)``."""
        assert self._transport is not None
        return self._transport.get_extra_info("sockname")

    @property
    def port(self) -> int:
        """The bound UDP port (useful after binding port 0)."""
        return self.address[1]

    @property
    def sessions(self) -> frozenset[ServerSession]:
        """The sessions currently known, authenticated or not."""
        return frozenset(self._sessions.values())

    def close(self) -> None:
        """Say BYE to every peer and close the socket."""
        for session in list(self._sessions.values()):
            session.close("server shutting down")
        if self._transport is not None:
            self._transport.close()

    async def wait_closed(self) -> None:
        """Wait until the socket has closed."""
        await self._closed

    async def __aenter__(self) -> UdpServer:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()
        await self.wait_closed()

    def _datagram_received(self, datagram: bytes, addr: Address) -> None:
        t_recv_ns = time.monotonic_ns()
        session = self._sessions.get(addr)
        if session is not None and session.authenticated:
            self._handle(session, datagram, addr, t_recv_ns)
            return
        self._budget = (addr, len(datagram))
        try:
            self._handle(session, datagram, addr, t_recv_ns)
        finally:
            self._budget = None

    def _handle(
        self, session: ServerSession | None, datagram: bytes, addr: Address, t_recv_ns: int
    ) -> None:
        options = self.options
        try:
            if session is not None and session.authenticated:
                packet = decode_datagram(datagram, options.max_payload)
            elif options.max_handshake_payload < options.max_payload:
                limit = options.max_handshake_payload
                packet = decode_datagram(datagram, limit, "max_handshake_payload")
            else:
                packet = decode_datagram(datagram, options.max_payload)
        except ProtocolError as exc:
            if session is not None:
                session.fail(exc.code, str(exc))
            else:
                self._answer(addr, Error(exc.code, str(exc)))
            return
        restart = type(packet) is Hello and packet.stage == HelloStage.CLIENT_HELLO
        if restart and self._authenticator is not None:
            needed = challenge_size(packet.device_id)
            if len(datagram) < needed:
                self._answer(addr, Error(ErrorCode.MALFORMED,
                                         f"padding: a CLIENT_HELLO over UDP must be at least "
                                         f"{needed} bytes (a {HELLO_PADDING}-byte token), "
                                         f"got {len(datagram)}"))
                return
        if restart:
            if session is not None:
                session.connection_lost()
                self._forget(addr, session)
            session = self._open(addr)
            if session is None:
                return  # refused by the limits: no answer at all
        elif session is None:
            self._answer(addr, Error(ErrorCode.UNEXPECTED_PACKET,
                                     f"{type(packet).__name__.upper()} before authentication: "
                                     f"only HELLO is allowed until ACCEPT"))
            return
        elif type(packet) is Data and session.inflight >= self.options.max_inflight:
            return
        session.handle(packet, t_recv_ns)

    def _send(self, addr: Address, data: bytes | bytearray, authenticated: bool) -> None:
        """Send one datagram; to an unauthenticated address only within the reply budget."""
        transport = self._transport
        if transport is None:
            return
        if not authenticated:
            budget = self._budget[1] if self._budget and self._budget[0] == addr else 0
            fitted = fit_reply(data, budget)
            if fitted is None:
                logger.debug("not sending %d bytes to unauthenticated %s (budget %d)",
                             len(data), peer_name(addr), budget)
                return
            self._budget = (addr, budget - len(fitted))
            data = fitted
        transport.sendto(data, addr)

    def _answer(self, addr: Address, packet: Error) -> None:
        self._send(addr, encode(packet), authenticated=False)

    def _open(self, addr: Address) -> ServerSession | None:
        source = source_address(addr)

        def evict() -> None:
            session.connection_lost()
            self._forget(addr, session)

        ticket = self.limiter.admit(source, evict)
        if ticket is None:
            return None

        def write(data: bytes | bytearray) -> None:
            self._send(addr, data, session.authenticated)

        def forget() -> None:
            self._forget(addr, session)

        limiter = self.limiter
        session = ServerSession(
            peer=peer_name(addr),
            handler=self._handler,
            authenticator=self._authenticator,
            options=self.options,
            write=write,
            close_transport=forget,
            source=source,
            on_handshake_over=lambda: limiter.release(ticket),
        )
        self._sessions[addr] = session
        return session

    def _forget(self, addr: Address, session: ServerSession) -> None:
        if self._sessions.get(addr) is session:
            del self._sessions[addr]
            if self.options.on_session_closed is not None:
                self.options.on_session_closed(session)

    def _connection_lost(self) -> None:
        for session in list(self._sessions.values()):
            session.connection_lost()
        self._sessions.clear()
        if not self._closed.done():
            self._closed.set_result(None)


class _DatagramServerProtocol(asyncio.DatagramProtocol):
    def __init__(self, server: UdpServer) -> None:
        self._server = server

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._server._transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._server._datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:
        logger.debug("UDP send error: %s", exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._server._connection_lost()


async def serve_udp(
    host: str,
    port: int,
    handler: ActionHandler,
    *,
    keys: Mapping[str, bytes] | None,
    options: ServerOptions = DEFAULT_UDP_OPTIONS,
) -> UdpServer:
    """Serve bridge sessions over UDP; ``options.max_payload`` is capped to one datagram."""
    server = UdpServer(handler, keys, options)
    loop = asyncio.get_running_loop()
    await loop.create_datagram_endpoint(
        lambda: _DatagramServerProtocol(server), local_addr=(host, port)
    )
    return server


class _DatagramClientProtocol(asyncio.DatagramProtocol):
    def __init__(self, max_payload: int) -> None:
        self._max_payload = max_payload
        self.connection: Connection

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        datagrams = cast(asyncio.DatagramTransport, transport)
        self.connection = Connection(
            datagrams.sendto, datagrams.close, max_payload=self._max_payload
        )

    def datagram_received(self, data: bytes, addr: Address) -> None:
        try:
            packet = decode_datagram(data, self._max_payload)
        except ProtocolError as exc:
            # A lossy link may corrupt one datagram; that alone is no reason to hang up.
            logger.warning("dropping bad datagram from server: %s", exc)
            return
        self.connection.deliver(packet)

    def error_received(self, exc: Exception) -> None:
        logger.debug("UDP error: %s", exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self.connection.connection_lost(exc)


async def connect_udp(
    host: str,
    port: int,
    *,
    device_id: str,
    key: bytes | None,
    max_payload: int = MAX_DATAGRAM_PAYLOAD,
    timeout: float = 2.0,
    attempts: int = 3,
    bundle: BundleClaim | None = None,
) -> Connection:
    """Open a UDP link and authenticate, retransmitting the handshake up to ``attempts``;
    ``bundle`` is announced in the CLIENT_HELLO (see ``bridge.connect_tcp``).

    Use ``request(data, timeout=...)`` on the result: a lost datagram never gets an ACTION.
    """
    loop = asyncio.get_running_loop()
    _, protocol = await loop.create_datagram_endpoint(
        lambda: _DatagramClientProtocol(min(max_payload, MAX_DATAGRAM_PAYLOAD)),
        remote_addr=(host, port),
    )
    return await open_authenticated(
        protocol.connection, device_id, key, timeout=timeout, attempts=attempts,
        padding=HELLO_PADDING, bundle=bundle,
    )
