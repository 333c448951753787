"""The server side of one peer: handshake state machine and packet dispatch.

A session is transport-neutral: the stream and datagram servers feed it decoded packets
and give it two callbacks, one that writes bytes to the peer and one that ends the peer's
connection. Any misbehaviour of the peer ends in ``fail``: an ERROR packet, then close.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass

from .auth import Authenticator
from .codecs import ActionValue
from .errors import ErrorCode, ProtocolError, code_name
from .limits import (
    DEFAULT_MAX_UNAUTHENTICATED_PER_ADDRESS,
    HandshakeLimiter,
    default_max_unauthenticated,
)
from .packets import (
    HELLO_MAX_PAYLOAD,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    Action,
    BundleClaim,
    Bye,
    Control,
    Data,
    Error,
    Heartbeat,
    Hello,
    HelloStage,
    Packet,
    encode,
)

logger = logging.getLogger(__name__)

ActionHandler = Callable[
    ["ServerSession", Data], "ActionValue | None | Awaitable[ActionValue | None]"
]
"""Maps one DATA packet to an action value (or None: no ACTION is sent); may be async."""

ControlHandler = Callable[["ServerSession", Control], "Packet | None | Awaitable[Packet | None]"]
"""Handles one CONTROL packet and may return a packet to send back; may be async."""

AdmitHandler = Callable[[str, str, "BundleClaim | None"], "Error | None"]
"""``admit(device_id, peer, bundle)``: called once a peer has authenticated, before ACCEPT,
with the bundle its CLIENT_HELLO announced (None: it announced none); an ``Error`` returned is
sent instead of ACCEPT and the session ends."""


HANDSHAKE_MAX_PAYLOAD = 1024
"""Default limit on any payload read before a session is authenticated."""


@dataclass(frozen=True)
class ServerOptions:
    """Per-session limits shared by every transport's server."""

    max_payload: int = MAX_PAYLOAD
    """Largest payload accepted from a peer (at most MAX_PAYLOAD)."""
    max_handshake_payload: int = HANDSHAKE_MAX_PAYLOAD
    """Largest payload accepted before ACCEPT (at least HELLO_MAX_PAYLOAD, 515 bytes).

    A longer header is refused with ERROR(OVERSIZED) before any of its payload is read,
    so an unauthenticated peer cannot make the server buffer more than this.
    """
    handshake_timeout: float = 10.0
    """Seconds a peer has to complete authentication."""
    packet_timeout: float | None = 10.0
    """Seconds a stream may hold a partial packet without sending another byte (None: no
    limit); then the peer gets ERROR(TIMEOUT)."""
    idle_timeout: float | None = None
    """Seconds without any packet from an authenticated peer before it is dropped."""
    max_inflight: int = 64
    """Async handler calls outstanding per peer before the server stops reading from it."""
    max_unauthenticated: int | None = None
    """Sessions connected but not yet authenticated, all sources together (None: 256, at
    most a quarter of RLIMIT_NOFILE); beyond it the oldest unauthenticated session of the
    busiest source is dropped. Authenticated sessions do not count."""
    max_unauthenticated_per_address: int = DEFAULT_MAX_UNAUTHENTICATED_PER_ADDRESS
    """Unauthenticated sessions one source address (IPv6: one /64; Unix: one uid) may hold;
    a further connection from it is refused, and its pending challenges are bounded alike."""
    control_handler: ControlHandler | None = None
    """Receives CONTROL packets; without one they are ignored."""
    admit: AdmitHandler | None = None
    """Checks each authenticated peer before ACCEPT (its device id and announced bundle);
    without one every authenticated peer is accepted."""
    on_session_closed: Callable[[ServerSession], None] | None = None
    """Called once when a session ends, so handlers can drop per-session state."""

    def __post_init__(self) -> None:
        if not 0 < self.max_payload <= MAX_PAYLOAD:
            raise ValueError(f"max_payload {self.max_payload} is not in 1..{MAX_PAYLOAD}")
        if not HELLO_MAX_PAYLOAD <= self.max_handshake_payload <= MAX_PAYLOAD:
            raise ValueError(
                f"max_handshake_payload {self.max_handshake_payload} is not in "
                f"{HELLO_MAX_PAYLOAD}..{MAX_PAYLOAD}"
            )
        for name in ("handshake_timeout", "packet_timeout", "idle_timeout"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} {value} is not a positive number of seconds")
        if self.max_inflight < 1:
            raise ValueError(f"max_inflight {self.max_inflight} is less than 1")
        if self.max_unauthenticated is not None and self.max_unauthenticated < 1:
            raise ValueError(f"max_unauthenticated {self.max_unauthenticated} is less than 1")
        if self.max_unauthenticated_per_address < 1:
            raise ValueError(f"max_unauthenticated_per_address "
                             f"{self.max_unauthenticated_per_address} is less than 1")

    @property
    def handshake_payload_limit(self) -> int:
        """The payload limit in force until a session is authenticated."""
        return min(self.max_payload, self.max_handshake_payload)

    @property
    def unauthenticated_limit(self) -> int:
        """``max_unauthenticated``, or its default read from RLIMIT_NOFILE now."""
        if self.max_unauthenticated is not None:
            return self.max_unauthenticated
        return default_max_unauthenticated()


DEFAULT_OPTIONS = ServerOptions()


class _State:
    AWAIT_HELLO = "await-hello"
    AWAIT_RESPONSE = "await-response"
    READY = "ready"
    CLOSED = "closed"


class ServerSession:
    """One peer as the server sees it.

    Handlers receive the session: ``device_id`` and ``peer`` identify the sender, ``send``
    pushes a packet to it and ``close`` ends it.
    """

    def __init__(
        self,
        *,
        peer: str,
        handler: ActionHandler,
        authenticator: Authenticator | None,
        options: ServerOptions,
        write: Callable[[bytes | bytearray], None],
        close_transport: Callable[[], None],
        set_paused: Callable[[bool], None] | None = None,
        source: str | None = None,
        on_handshake_over: Callable[[], None] | None = None,
    ) -> None:
        """``source`` is the address per-source limits count the peer by (default ``peer``);
        ``on_handshake_over`` is called once, when the session authenticates or ends."""
        self.peer = peer
        self.source = peer if source is None else source
        self._on_handshake_over = on_handshake_over
        self.device_id: str | None = None
        self.bundle: BundleClaim | None = None
        """The encoder bundle the peer's CLIENT_HELLO announced (None: none announced)."""
        self._handler = handler
        self._authenticator = authenticator
        self._options = options
        self._write = write
        self._close_transport = close_transport
        self._set_paused = set_paused
        self._state = _State.AWAIT_HELLO
        self._nonce = b""
        self._tasks: set[asyncio.Task] = set()
        self._loop = asyncio.get_running_loop()
        self._last_seen = time.monotonic()
        self._timer: asyncio.TimerHandle | None = self._loop.call_later(
            options.handshake_timeout, self._handshake_expired
        )

    @property
    def authenticated(self) -> bool:
        """Whether the handshake has completed and DATA is accepted."""
        return self._state == _State.READY

    @property
    def closed(self) -> bool:
        """Whether the session has ended; later packets are ignored."""
        return self._state == _State.CLOSED

    @property
    def inflight(self) -> int:
        """Async handler calls not yet finished."""
        return len(self._tasks)

    def send(self, packet: Packet) -> None:
        """Write ``packet`` to the peer (dropped silently once the session is closed)."""
        if self._state != _State.CLOSED:
            self._write(encode(packet, self._options.max_payload))

    def close(self, reason: str = "") -> None:
        """Say BYE and end the session."""
        if self._state != _State.CLOSED:
            self.send(Bye(reason))
            self._end()

    def fail(self, code: ErrorCode | int, message: str) -> None:
        """Send ERROR(code, message) and end the session."""
        if self._state != _State.CLOSED:
            logger.info("closing %s (%s): %s: %s", self.peer, self.device_id, code_name(code),
                        message)
            self.send(Error(code, message))
            self._end()

    def connection_lost(self) -> None:
        """The transport is gone: stop timers and pending handler calls."""
        self._end(close_transport=False)

    def handle(self, packet: Packet, t_recv_ns: int) -> None:
        """Act on one packet received at ``t_recv_ns`` (server monotonic clock)."""
        kind = type(packet)
        if self._state == _State.READY:
            self._last_seen = time.monotonic()
            if kind is Data:
                self._on_data(packet, t_recv_ns)
            elif kind is Heartbeat:
                if not packet.echo:
                    self.send(Heartbeat(packet.t_ns, echo=True))
            elif kind is Control:
                self._on_control(packet)
            elif kind is Bye:
                self.close("bye")
            elif kind is Error:
                logger.info("peer %s reported %s", self.peer, packet)
                self._end()
            else:
                self.fail(ErrorCode.UNEXPECTED_PACKET, f"{_describe(packet)} after authentication")
        elif self._state == _State.CLOSED:
            return
        elif kind is not Hello:
            self.fail(
                ErrorCode.UNEXPECTED_PACKET,
                f"{_describe(packet)} before authentication: only HELLO is allowed until ACCEPT",
            )
        elif self._state == _State.AWAIT_HELLO:
            self._on_client_hello(packet)
        elif self._state == _State.AWAIT_RESPONSE:
            self._on_response(packet)

    def _on_client_hello(self, packet: Packet) -> None:
        if type(packet) is not Hello or packet.stage != HelloStage.CLIENT_HELLO:
            self.fail(ErrorCode.UNEXPECTED_PACKET, f"expected HELLO, got {_describe(packet)}")
            return
        if packet.version != PROTOCOL_VERSION:
            self._unsupported_version(packet.version)
            return
        self.device_id = packet.device_id
        try:
            self.bundle = BundleClaim.from_token(packet.token)
        except ProtocolError as exc:
            self.fail(exc.code, str(exc))
            return
        if self._authenticator is None:
            self._accept()
            return
        self._nonce = self._authenticator.challenge(packet.device_id, packet.version,
                                                    source=self.source)
        self._state = _State.AWAIT_RESPONSE
        self.send(Hello(HelloStage.CHALLENGE, packet.device_id, self._nonce))

    def _unsupported_version(self, version: int) -> None:
        self.fail(
            ErrorCode.UNSUPPORTED_VERSION,
            f"protocol version {version} is not supported (server speaks {PROTOCOL_VERSION})",
        )

    def _on_response(self, packet: Packet) -> None:
        if type(packet) is not Hello or packet.stage != HelloStage.RESPONSE:
            self.fail(
                ErrorCode.UNEXPECTED_PACKET, f"expected HELLO RESPONSE, got {_describe(packet)}"
            )
            return
        assert self._authenticator is not None and self.device_id is not None
        if packet.version != PROTOCOL_VERSION:
            self._unsupported_version(packet.version)
            return
        if packet.device_id != self.device_id or not self._authenticator.verify(
            self._nonce, self.device_id, packet.version, packet.token
        ):
            self.fail(ErrorCode.AUTH_FAILED, f"authentication failed for device {self.device_id!r}")
            return
        self._accept()

    def _accept(self) -> None:
        if not self._admitted():
            return
        self._state = _State.READY
        self._cancel_timer()
        self._handshake_over()
        if self._options.idle_timeout is not None:
            self._timer = self._loop.call_later(self._options.idle_timeout, self._idle_check)
        self.send(Hello(HelloStage.ACCEPT, self.device_id or ""))

    def _admitted(self) -> bool:
        """Whether ``options.admit`` lets the peer in; if not, its ERROR has been sent."""
        admit = self._options.admit
        if admit is None:
            return True
        try:
            refusal = admit(self.device_id or "", self.peer, self.bundle)
        except Exception:
            self._handler_crashed("admission check")
            return False
        if refusal is None:
            return True
        if self._authenticator is not None:
            # The RESPONSE proved the peer holds its key at this address, so the whole reason
            # may go (over UDP an unauthenticated address gets no more than it sent).
            self._state = _State.READY
        self.fail(refusal.code, refusal.message)
        return False

    def _on_data(self, data: Data, t_recv_ns: int) -> None:
        try:
            result = self._handler(self, data)
        except Exception:
            self._handler_crashed("action handler")
            return
        if inspect.isawaitable(result):
            self._track(self._reply_later(result, data, t_recv_ns))
        else:
            self._reply(data, t_recv_ns, result)

    def _on_control(self, control: Control) -> None:
        handler = self._options.control_handler
        if handler is None:
            logger.debug(
                "ignoring CONTROL %r from %s: no control handler", control.command, self.peer
            )
            return
        try:
            result = handler(self, control)
        except Exception:
            self._handler_crashed("control handler")
            return
        if inspect.isawaitable(result):
            self._track(self._send_later(result))
        elif result is not None:
            self.send(result)

    def _reply(self, data: Data, t_recv_ns: int, value: ActionValue | None) -> None:
        if value is None:
            return
        action = Action(
            data.stream_id, data.seq, value, data.t_send_ns, t_recv_ns, time.monotonic_ns()
        )
        try:
            self.send(action)
        except ProtocolError as exc:
            logger.error("action handler returned an unencodable action: %s", exc)
            self.fail(ErrorCode.INTERNAL, "server produced an invalid action")

    async def _reply_later(self, pending: Awaitable, data: Data, t_recv_ns: int) -> None:
        try:
            value = await pending
        except Exception:
            self._handler_crashed("action handler")
            return
        self._reply(data, t_recv_ns, value)

    async def _send_later(self, pending: Awaitable) -> None:
        try:
            packet = await pending
        except Exception:
            self._handler_crashed("control handler")
            return
        if packet is not None:
            self.send(packet)

    def _track(self, coroutine) -> None:
        task = self._loop.create_task(coroutine)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        if len(self._tasks) == self._options.max_inflight and self._set_paused:
            self._set_paused(True)

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if len(self._tasks) == self._options.max_inflight - 1 and self._set_paused:
            self._set_paused(False)

    def _handler_crashed(self, which: str) -> None:
        logger.exception("%s failed for %s (%s)", which, self.peer, self.device_id)
        self.fail(ErrorCode.INTERNAL, f"{which} failed")

    def _handshake_expired(self) -> None:
        self._timer = None
        self.fail(
            ErrorCode.TIMEOUT,
            f"no authentication within handshake_timeout {self._options.handshake_timeout} s",
        )

    def _idle_check(self) -> None:
        timeout = self._options.idle_timeout
        assert timeout is not None
        idle = time.monotonic() - self._last_seen
        if idle >= timeout:
            self._timer = None
            self.fail(ErrorCode.TIMEOUT, f"idle {idle:.1f} s exceeds idle_timeout {timeout} s")
        else:
            self._timer = self._loop.call_later(timeout - idle, self._idle_check)

    def _handshake_over(self) -> None:
        callback, self._on_handshake_over = self._on_handshake_over, None
        if callback is not None:
            callback()

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _end(self, close_transport: bool = True) -> None:
        if self._state == _State.CLOSED:
            return
        if self._state == _State.AWAIT_RESPONSE and self._authenticator is not None:
            self._authenticator.discard(self._nonce)
        self._state = _State.CLOSED
        self._cancel_timer()
        self._handshake_over()
        current = asyncio.current_task(self._loop)
        for task in self._tasks:
            if task is not current:
                task.cancel()
        if close_transport:
            self._close_transport()


def _describe(packet: Packet) -> str:
    if type(packet) is Hello:
        return f"HELLO {packet.stage.name}"
    return type(packet).__name__.upper()


def handshake_guards(keys: Mapping[str, bytes] | None, options: ServerOptions,
                     where: str) -> tuple[Authenticator | None, HandshakeLimiter]:
    """What every server transport checks before a peer is authenticated: the authenticator
    (None for an open server; its pending challenges bounded per source) and the counter of
    unauthenticated sessions (see ``bridge.limits``); `where` names the server in log lines."""
    authenticator = (
        Authenticator(keys, max_pending_per_source=options.max_unauthenticated_per_address)
        if keys is not None
        else None
    )
    limiter = HandshakeLimiter(options.unauthenticated_limit,
                               options.max_unauthenticated_per_address, where=where)
    return authenticator, limiter
