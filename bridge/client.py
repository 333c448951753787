"""Client connections: authenticated links to a bridge server over TCP or Unix sockets."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import ssl
from collections.abc import Awaitable, Callable

from ._net import set_nodelay
from .auth import auth_response
from .errors import ConnectionClosed, ProtocolError, RemoteError
from .framing import StreamDecoder
from .packets import (
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    Action,
    BundleClaim,
    Bye,
    Data,
    Error,
    Heartbeat,
    Hello,
    HelloStage,
    Packet,
    encode,
)

logger = logging.getLogger(__name__)

_CLOSED = object()


_MAX_ABANDONED = 4096


class Connection:
    """One authenticated link to a server, whatever the transport.

    ``request`` sends a DATA packet and returns the matching ACTION; many requests may be
    in flight at once (they are matched by stream id and sequence number). Every other
    packet, and ACTIONs nobody is waiting for, are returned by ``recv`` (except late ACTIONs
    of requests that timed out: those are dropped and counted in ``late_actions``). Heartbeat probes
    from the server are answered automatically.
    """

    def __init__(
        self,
        write: Callable[[bytes | bytearray], None],
        close_transport: Callable[[], None],
        *,
        max_payload: int = MAX_PAYLOAD,
    ) -> None:
        self.device_id: str | None = None
        self.max_payload = max_payload
        self._write = write
        self._close_transport = close_transport
        self._loop = asyncio.get_running_loop()
        self._inbox: asyncio.Queue = asyncio.Queue()
        self._pending: dict[tuple[int, int], asyncio.Future[Action]] = {}
        # Requests that timed out, oldest first: their late ACTIONs are counted and dropped.
        self._abandoned: dict[tuple[int, int], bool] = {}
        self.late_actions = 0
        self.remote_error: RemoteError | None = None
        """The last ERROR the server sent (it closes the connection after one), if any."""
        self._closed = False
        self._lost: asyncio.Future[None] = self._loop.create_future()
        self._writable: asyncio.Future[None] | None = None

    @property
    def closed(self) -> bool:
        """Whether the connection has ended."""
        return self._closed

    async def send(self, packet: Packet) -> None:
        """Send one packet, waiting while the transport's write buffer is full."""
        if self._closed:
            raise ConnectionClosed("connection is closed")
        self._write(encode(packet, self.max_payload))
        if self._writable is not None:
            await asyncio.shield(self._writable)

    async def recv(self) -> Packet:
        """The next packet not consumed by ``request``; ConnectionClosed after the end."""
        packet = await self._inbox.get()
        if packet is _CLOSED:
            self._inbox.put_nowait(_CLOSED)
            raise ConnectionClosed("connection is closed")
        return packet

    async def request(self, data: Data, timeout: float | None = None) -> Action:
        """Send ``data`` and wait (at most ``timeout`` seconds) for its ACTION.

        Raises RemoteError if the server answers with ERROR, ConnectionClosed if the
        connection ends first, and TimeoutError on timeout (e.g. a lost datagram).
        """
        key = (data.stream_id, data.seq)
        if key in self._pending:
            raise ValueError(f"a request for stream {key[0]} seq {key[1]} is already pending")
        reply = self._loop.create_future()
        self._pending[key] = reply
        try:
            await self.send(data)
            if timeout is None:
                return await reply
            return await asyncio.wait_for(reply, timeout)
        finally:
            if self._pending.get(key) is reply:
                del self._pending[key]
                if reply.cancelled() or not reply.done():  # timed out or cancelled
                    self._abandoned[key] = True
                    if len(self._abandoned) > _MAX_ABANDONED:
                        del self._abandoned[next(iter(self._abandoned))]

    async def close(self, reason: str = "") -> None:
        """Say BYE, close the transport and wait until it is gone."""
        if not self._closed:
            with contextlib.suppress(OSError, RuntimeError):
                self._write(encode(Bye(reason)))
            self._close_transport()
        await self._lost

    async def __aenter__(self) -> Connection:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    # Called by the transport's protocol object.

    def deliver(self, packet: Packet) -> None:
        """Route one received packet to its waiting request or to the inbox."""
        kind = type(packet)
        if kind is Action:
            reply = self._pending.pop((packet.stream_id, packet.seq), None)
            if reply is not None:
                if not reply.done():
                    reply.set_result(packet)
                return
            if self._abandoned.pop((packet.stream_id, packet.seq), False):
                # Its request gave up (deadline passed): count it, never queue it unread.
                self.late_actions += 1
                return
        elif kind is Heartbeat and not packet.echo:
            self._write(encode(Heartbeat(packet.t_ns, echo=True)))
            return
        elif kind is Error:
            self.remote_error = RemoteError(packet.code, packet.message)
            self._fail_pending(self.remote_error)
        self._inbox.put_nowait(packet)

    def protocol_failed(self, exc: ProtocolError) -> None:
        """The server sent bytes that break the protocol: report it and hang up."""
        logger.warning("server broke the protocol: %s", exc)
        self._fail_pending(exc)
        with contextlib.suppress(OSError, RuntimeError):
            self._write(encode(Error(exc.code, str(exc))))
        self._close_transport()

    def connection_lost(self, exc: Exception | None) -> None:
        """The transport has closed."""
        self._closed = True
        self._fail_pending(ConnectionClosed(f"connection lost: {exc}" if exc else "closed"))
        self._inbox.put_nowait(_CLOSED)
        self.resume_writing()
        if not self._lost.done():
            self._lost.set_result(None)

    def pause_writing(self) -> None:
        """The transport's write buffer is full: make ``send`` wait."""
        if self._writable is None:
            self._writable = self._loop.create_future()

    def resume_writing(self) -> None:
        """The transport can take more data."""
        if self._writable is not None:
            if not self._writable.done():
                self._writable.set_result(None)
            self._writable = None

    def _fail_pending(self, exc: BaseException) -> None:
        pending, self._pending = self._pending, {}
        for reply in pending.values():
            if not reply.done():
                reply.set_exception(exc)


async def authenticate(
    connection: Connection,
    device_id: str,
    key: bytes | None,
    *,
    timeout: float,
    attempts: int = 1,
    padding: int = 0,
    bundle: BundleClaim | None = None,
) -> None:
    """Run the HELLO handshake; each attempt waits at most ``timeout`` seconds.

    Retrying (``attempts`` > 1) is for datagram transports, where a HELLO can be lost;
    a new CLIENT_HELLO restarts the handshake on the server. The CLIENT_HELLO's token is
    ``bundle``'s claim (the device's encoder bundle, checked by the server), zero-filled to at
    least ``padding`` bytes (UDP servers answer only a CLIENT_HELLO as long as their reply).
    """
    token = bundle.to_token() if bundle is not None else b""
    token += bytes(max(0, padding - len(token)))
    for attempt in range(1, attempts + 1):
        try:
            await asyncio.wait_for(_handshake(connection, device_id, key, token), timeout)
        except asyncio.TimeoutError:
            if attempt == attempts:
                raise TimeoutError(
                    f"no handshake reply within {timeout} s after {attempts} attempt(s)"
                ) from None
            _discard_queued(connection)
        else:
            connection.device_id = device_id
            return


async def _handshake(
    connection: Connection, device_id: str, key: bytes | None, token: bytes = b""
) -> None:
    await connection.send(Hello(HelloStage.CLIENT_HELLO, device_id, token))
    reply = await _next_hello(connection)
    if reply.stage == HelloStage.CHALLENGE:
        if key is None:
            raise ValueError(f"server requires a key for device {device_id!r}")
        token = auth_response(key, reply.token, device_id, PROTOCOL_VERSION)
        await connection.send(Hello(HelloStage.RESPONSE, device_id, token))
        reply = await _next_hello(connection)
    if reply.stage != HelloStage.ACCEPT:
        raise ProtocolError(f"expected HELLO ACCEPT, got HELLO {reply.stage.name}")


async def _next_hello(connection: Connection) -> Hello:
    packet = await connection.recv()
    if type(packet) is Error:
        raise RemoteError(packet.code, packet.message)
    if type(packet) is not Hello:
        raise ProtocolError(f"expected HELLO during handshake, got {type(packet).__name__}")
    return packet


def _discard_queued(connection: Connection) -> None:
    queue = connection._inbox
    while not queue.empty():
        if queue.get_nowait() is _CLOSED:
            queue.put_nowait(_CLOSED)
            return


async def open_authenticated(
    connection: Connection,
    device_id: str,
    key: bytes | None,
    *,
    timeout: float,
    attempts: int = 1,
    padding: int = 0,
    bundle: BundleClaim | None = None,
) -> Connection:
    """Authenticate a freshly opened connection, closing it if that fails."""
    try:
        await authenticate(
            connection, device_id, key, timeout=timeout, attempts=attempts, padding=padding,
            bundle=bundle,
        )
    except BaseException:
        await connection.close()
        raise
    return connection


class _StreamClientProtocol(asyncio.Protocol):
    def __init__(self, max_payload: int) -> None:
        self._decoder = StreamDecoder(max_payload)
        self._max_payload = max_payload
        self.connection: Connection

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        set_nodelay(transport)
        self.connection = Connection(
            transport.write, transport.close, max_payload=self._max_payload
        )

    def data_received(self, data: bytes) -> None:
        try:
            packets = self._decoder.feed(data)
        except ProtocolError as exc:
            self.connection.protocol_failed(exc)
            return
        deliver = self.connection.deliver
        for packet in packets:
            deliver(packet)

    def eof_received(self) -> bool:
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self.connection.connection_lost(exc)

    def pause_writing(self) -> None:
        self.connection.pause_writing()

    def resume_writing(self) -> None:
        self.connection.resume_writing()


async def _connect_stream(
    open_transport: Callable[
        [Callable[[], asyncio.Protocol]], Awaitable[tuple[asyncio.BaseTransport, asyncio.Protocol]]
    ],
    device_id: str,
    key: bytes | None,
    max_payload: int,
    timeout: float,
    bundle: BundleClaim | None = None,
) -> Connection:
    _, protocol = await asyncio.wait_for(
        open_transport(lambda: _StreamClientProtocol(max_payload)), timeout
    )
    assert isinstance(protocol, _StreamClientProtocol)
    return await open_authenticated(protocol.connection, device_id, key, timeout=timeout,
                                    bundle=bundle)


async def connect_tcp(
    host: str,
    port: int,
    *,
    device_id: str,
    key: bytes | None,
    ssl_context: ssl.SSLContext | None = None,
    server_hostname: str | None = None,
    max_payload: int = MAX_PAYLOAD,
    timeout: float = 10.0,
    bundle: BundleClaim | None = None,
) -> Connection:
    """Connect over TCP (TLS when ``ssl_context`` is given) and authenticate as ``device_id``.

    ``key`` is the device's key, or None for a server that runs without keys; ``bundle``
    announces the device's encoder bundle in the CLIENT_HELLO (None: announce none).
    Raises RemoteError when the server rejects the handshake.
    """
    loop = asyncio.get_running_loop()
    tls = {"ssl": ssl_context, "server_hostname": server_hostname} if ssl_context else {}
    return await _connect_stream(
        lambda factory: loop.create_connection(factory, host, port, **tls),
        device_id,
        key,
        max_payload,
        timeout,
        bundle,
    )


async def connect_unix(
    path: str | os.PathLike[str],
    *,
    device_id: str,
    key: bytes | None,
    ssl_context: ssl.SSLContext | None = None,
    server_hostname: str | None = None,
    max_payload: int = MAX_PAYLOAD,
    timeout: float = 10.0,
    bundle: BundleClaim | None = None,
) -> Connection:
    """Connect over a Unix domain socket and authenticate; see ``connect_tcp``."""
    loop = asyncio.get_running_loop()
    tls = {"ssl": ssl_context, "server_hostname": server_hostname} if ssl_context else {}
    return await _connect_stream(
        lambda factory: loop.create_unix_connection(factory, os.fspath(path), **tls),
        device_id,
        key,
        max_payload,
        timeout,
        bundle,
    )
