"""NATS transport: bridge packets carried as NATS messages through a hub (CALF NEXUS).

Devices and policy servers both connect outbound to a NATS server (the hub), each with its
own NKey, so a device behind NAT reaches a server on another network. Every bridge packet
travels unchanged, header included, as the payload of one NATS message (docs/nexus.md):

- a device publishes to ``pinfactory.<policy>.<device>`` with the reply subject
  ``_INBOX.<device>.<policy>.<nuid>`` (one inbox per connection, which it subscribes to);
- the policy servers of ``<policy>`` subscribe to ``pinfactory.<policy>.*`` in the queue
  group ``pinfactory-<policy>``, so each message goes to exactly one of them, and publish
  their answers (ACTION, HELLO ACCEPT, ERROR, HEARTBEAT echoes) to the message's reply subject.
  The hub lets a server of ``<policy>`` publish only to ``_INBOX.*.<policy>.>``: inboxes of
  devices talking to its own policy.

The hub authenticates the device (NKey nonce signing) and its permissions let the device
publish only on its own subjects, so the subject names the sender: the HELLO handshake is
one stateless exchange (CLIENT_HELLO, then ACCEPT or ERROR) that any server of the group can
answer. ACTIONs are matched by ``(stream_id, seq)`` exactly as over TCP (``Connection``).

nats-py is this module's only dependency beyond the standard library; it is imported when a
connection is made, so the rest of the bridge works without it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import ssl
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from .client import Connection, open_authenticated
from .errors import AccessRefused, ConnectionClosed, ErrorCode, ProtocolError
from .framing import decode_datagram
from .packets import (
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    BundleClaim,
    Data,
    Error,
    Hello,
    HelloStage,
    encode,
)
from .secure_files import check_private
from .session import ActionHandler, ServerOptions, ServerSession, _State

log = logging.getLogger(__name__)

SUBJECT_ROOT = "pinfactory"
"""First token of every request subject."""
INBOX_ROOT = "_INBOX"
"""First token of every reply subject; the second is the device's name, the third the
policy's."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""Device and policy names: one NATS subject token (no dots, wildcards or spaces)."""
DEFAULT_NATS_OPTIONS = ServerOptions(idle_timeout=60.0)
"""A device that sends nothing for a minute is forgotten (silently: it may be talking to
another server of the queue group)."""
NO_RESPONDERS = "503"
DEVICE_RECONNECT_ATTEMPTS = 10
"""A device's client retries each hub URL this often (0.5 s apart) before its connection
counts as lost and the run loop reconnects with its own backoff."""


def check_name(value: str, what: str) -> str:
    """``value`` if it is a valid subject token, else ValueError naming ``what``."""
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        raise ValueError(f"{what} = {value!r}: must be 1..64 characters of A-Z, a-z, 0-9, "
                         f"'_' or '-' (one NATS subject token)")
    return value


def request_subject(policy: str, device: str) -> str:
    """The subject a device publishes its packets to."""
    return f"{SUBJECT_ROOT}.{check_name(policy, 'policy')}.{check_name(device, 'device')}"


def serve_subject(policy: str) -> str:
    """The subject the servers of ``policy`` subscribe to."""
    return f"{SUBJECT_ROOT}.{check_name(policy, 'policy')}.*"


def queue_group(policy: str) -> str:
    """The queue group the servers of ``policy`` join."""
    return f"{SUBJECT_ROOT}-{check_name(policy, 'policy')}"


def inbox_prefix(device: str, policy: str) -> str:
    """Reply subjects of ``device`` talking to ``policy`` are ``<this>.<nuid>``."""
    return f"{INBOX_ROOT}.{check_name(device, 'device')}.{check_name(policy, 'policy')}"


def policy_inboxes(policy: str) -> str:
    """The reply subjects the servers of ``policy`` may publish to (a hub permission)."""
    return f"{INBOX_ROOT}.*.{check_name(policy, 'policy')}.>"


def split_servers(servers: str | Sequence[str]) -> list[str]:
    """Hub URLs from a comma-separated string or a list; ValueError if there are none."""
    urls = [u.strip() for u in (servers.split(",") if isinstance(servers, str) else servers)]
    urls = [u for u in urls if u]
    if not urls:
        raise ValueError("hub url: give at least one nats:// or tls:// URL")
    for url in urls:
        if not re.fullmatch(r"(nats|tls)://[^\s/]+", url):
            raise ValueError(f"hub url = {url!r}: expected nats://HOST:PORT or tls://HOST:PORT")
    return urls


@dataclass(frozen=True)
class NexusEndpoint:
    """Where and as whom to meet on the hub: its URLs, the policy, and this peer's NKey.

    The seed file is refused when it has group or world bits, unless
    ``insecure_permissions`` (``--insecure-permissions``)."""

    servers: tuple[str, ...]
    policy: str
    seed_file: str
    ca_file: str | None = None
    connect_timeout: float = 5.0
    insecure_permissions: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "servers", tuple(split_servers(list(self.servers))))
        check_name(self.policy, "policy")
        if not self.seed_file:
            raise ValueError("nexus seed file: give the NKey seed file of this peer")

    @property
    def url(self) -> str:
        return ",".join(self.servers)


def _import_nats() -> Any:
    try:
        import nats
    except ImportError:  # pragma: no cover - the nexus extra is missing
        raise RuntimeError("the NATS transport needs nats-py: pip install 'nats-py[nkeys]' "
                           "(the pinfactory 'nexus' extra)") from None
    return nats


def tls_context(ca_file: str | None) -> ssl.SSLContext | None:
    """A client TLS context trusting ``ca_file`` (None: the system's CAs, used for tls://)."""
    if ca_file is None:
        return None
    return ssl.create_default_context(cafile=ca_file)


CONNECT_ATTEMPTS = 2
"""Tries of each hub URL before a first connection fails."""


def _failure_reason(problems: list[Exception], final: BaseException) -> str:
    """The one reason a first connection failed: the hub's own word where it gave one (an
    ``-ERR`` such as 'Authorization Violation', a TLS refusal), else the last problem seen.
    The hub resets a refused client's socket, so that reset often comes last and must not
    hide the refusal."""
    from nats import errors

    def from_hub(problem: Exception) -> bool:
        if isinstance(problem, ssl.SSLError):
            return True
        return isinstance(problem, errors.Error) and not isinstance(
            problem, (errors.TimeoutError, errors.StaleConnectionError, errors.NoServersError))

    chosen = next((p for p in problems if from_hub(p)), problems[-1] if problems else final)
    return str(chosen) or type(chosen).__name__


def _credentials_refused(problems: list[Exception]) -> bool:
    """Whether the hub refused the NKey (an "Authorization Violation"): no retry with the same
    seed can succeed, unlike a hub that cannot be reached."""
    from nats import errors

    return any(isinstance(p, errors.AuthorizationError) or (
        isinstance(p, errors.Error) and "authorization" in str(p).lower()) for p in problems)


async def open_nats(endpoint: NexusEndpoint, *, name: str, inbox: str | None = None,
                    error_cb: Any = None, closed_cb: Any = None,
                    reconnect_attempts: int = -1) -> Any:
    """A connected nats-py client for ``endpoint``, or ConnectionError in one line.

    A hub that cannot be reached or refuses the TLS handshake raises ``ConnectionError``
    naming the hub URLs; one that refuses the NKey raises its subclass ``AccessRefused``.
    Once connected, nats-py reconnects by itself,
    ``reconnect_attempts`` times per URL (-1: for ever); then the client closes and
    ``closed_cb`` is awaited.
    """
    if not os.path.isfile(endpoint.seed_file):
        raise FileNotFoundError(f"NKey seed file {endpoint.seed_file}: not found")
    check_private(endpoint.seed_file, what="NKey seed file",
                  insecure_ok=endpoint.insecure_permissions)
    nats = _import_nats()
    from nats.errors import Error as NatsError

    try:
        from nkeys import NkeysError
    except ImportError:  # pragma: no cover - nats-py without its nkeys extra
        NkeysError = ()  # noqa: N806

    context = tls_context(endpoint.ca_file)
    if context is None and any(u.startswith("tls://") for u in endpoint.servers):
        context = ssl.create_default_context()
    problems: list[Exception] = []

    async def record(exc: Exception) -> None:
        problems.append(exc)
        if error_cb is not None:
            await error_cb(exc)

    kwargs: dict[str, Any] = {}
    if inbox is not None:
        kwargs["inbox_prefix"] = inbox
    client = nats.NATS()
    try:
        await asyncio.wait_for(client.connect(
            servers=list(endpoint.servers), name=name, nkeys_seed=endpoint.seed_file,
            tls=context, connect_timeout=max(1, round(endpoint.connect_timeout)),
            max_reconnect_attempts=CONNECT_ATTEMPTS, reconnect_time_wait=0.5,
            allow_reconnect=True, error_cb=record, closed_cb=closed_cb, **kwargs),
            endpoint.connect_timeout * CONNECT_ATTEMPTS + 1)
    except NkeysError as exc:
        with contextlib.suppress(Exception):
            await client.close()
        raise ValueError(f"NKey seed file {endpoint.seed_file}: not an NKey seed ({exc}); "
                         "`pinfactory nexus add-device` writes one") from None
    except (OSError, asyncio.TimeoutError, NatsError, ssl.SSLError) as exc:
        with contextlib.suppress(Exception):
            await client.close()
        why = _failure_reason(problems, exc)
        if _credentials_refused(problems):
            raise AccessRefused(f"hub {endpoint.url} refused the NKey of {name!r} (seed file "
                                f"{endpoint.seed_file}): {why}") from None
        raise ConnectionError(f"hub {endpoint.url} unreachable as {name!r}: {why}") from None
    client.options["max_reconnect_attempts"] = reconnect_attempts  # read at each reconnect
    return client


class NatsConnection(Connection):
    """A device's link through the hub: ``request`` / ``recv`` / ``close`` as over TCP."""

    def __init__(self, client: Any, subject: str, inbox: str, *,
                 max_payload: int = MAX_PAYLOAD) -> None:
        super().__init__(self._write_later, self._close_client, max_payload=max_payload)
        self.client = client
        self.subject = subject
        self.inbox = inbox
        self.reason = ""
        self.refused: AccessRefused | None = None
        """Set when the hub refused what this connection publishes or subscribes to (the NKey
        is another peer's): the connection is closed and not worth reopening."""
        self._subscription: Any = None
        self._closing: asyncio.Task | None = None

    async def start(self) -> None:
        """Subscribe to this connection's inbox."""
        self._subscription = await self.client.subscribe(self.inbox, cb=self._on_message)

    async def send(self, packet: Any) -> None:
        """Publish one packet to the device's subject, replies to this connection's inbox."""
        if self._closed:
            raise ConnectionClosed(self.reason or "connection is closed")
        await self.client.publish(self.subject, bytes(encode(packet, self.max_payload)),
                                  reply=self.inbox)

    def _write_later(self, data: bytes | bytearray) -> None:
        # Synchronous writes of the base class: heartbeat echoes and the BYE of close().
        if not self.client.is_closed:
            self._loop.create_task(self.client.publish(self.subject, bytes(data),
                                                       reply=self.inbox))

    def _close_client(self) -> None:
        if self._closing is None:
            self._closing = self._loop.create_task(self._shutdown())

    def hub_refused(self, refused: AccessRefused) -> None:
        """The hub refused a publish or subscribe of this connection: fail and close it."""
        if self.refused is None and not self._closed:
            self.refused = refused
            self.reason = str(refused)
            self._fail_pending(refused)
            self._close_client()

    async def _shutdown(self) -> None:
        try:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.client.close(), 2.0)
        finally:
            self.connection_lost(None)

    async def _on_message(self, msg: Any) -> None:
        headers = msg.headers or {}
        if headers.get("Status") == NO_RESPONDERS and not msg.data:
            self.reason = f"no policy server serves {self.subject} on the hub"
            self._fail_pending(ConnectionClosed(self.reason))
            self._close_client()
            return
        try:
            packet = decode_datagram(msg.data, self.max_payload)
        except ProtocolError as exc:
            log.warning("dropping a bad message from the hub on %s: %s", self.inbox, exc)
            return
        self.deliver(packet)


async def connect_nats(endpoint: NexusEndpoint, *, device_id: str,
                       max_payload: int = MAX_PAYLOAD, timeout: float = 5.0,
                       bundle: BundleClaim | None = None) -> NatsConnection:
    """Connect to the hub as ``device_id`` and say HELLO to the servers of the policy
    (announcing ``bundle``, see ``bridge.connect_tcp``).

    Raises ConnectionError when the hub is unreachable (``AccessRefused`` when it refuses the
    NKey),
    ConnectionClosed when no server of the policy is connected, RemoteError when a server
    refuses the HELLO and TimeoutError when nobody answers within ``timeout``.
    """
    subject = request_subject(endpoint.policy, device_id)
    prefix = inbox_prefix(device_id, endpoint.policy)
    holder: list[NatsConnection] = []

    async def closed() -> None:  # nats-py gave up reconnecting: the device reconnects itself
        if holder and not holder[0].closed and holder[0]._closing is None:
            holder[0].reason = f"lost the hub {endpoint.url}"
            holder[0].connection_lost(None)

    async def error(exc: Exception) -> None:  # the hub's word: only a refusal ends the link
        if holder and "permissions violation" in str(exc).lower():
            holder[0].hub_refused(AccessRefused(
                f"hub {endpoint.url} refused what {device_id!r} sends ({exc}): seed file "
                f"{endpoint.seed_file} is the NKey of another peer"))

    client = await open_nats(endpoint, name=device_id, inbox=prefix, closed_cb=closed,
                             error_cb=error, reconnect_attempts=DEVICE_RECONNECT_ATTEMPTS)
    connection = NatsConnection(client, subject, client.new_inbox(), max_payload=max_payload)
    holder.append(connection)
    try:
        await connection.start()
    except BaseException:
        await client.close()
        raise
    try:
        return await open_authenticated(connection, device_id, None, timeout=timeout,
                                        bundle=bundle)
    except ConnectionClosed:
        if connection.refused is not None:
            raise connection.refused from None
        raise ConnectionClosed(connection.reason or f"hub closed the link of {device_id!r}") \
            from None


class _NatsSession(ServerSession):
    """A session whose peer the hub has already authenticated (its subject names it)."""

    def accept_authenticated(self, device_id: str) -> None:
        """Skip the HELLO exchange: the hub checked the device's NKey."""
        self.device_id = device_id
        self._state = _State.READY
        self._cancel_timer()
        if self._options.idle_timeout is not None:
            self._timer = self._loop.call_later(self._options.idle_timeout, self._idle_check)

    def _idle_check(self) -> None:
        timeout = self._options.idle_timeout
        assert timeout is not None
        idle = time.monotonic() - self._last_seen
        if idle >= timeout:  # its requests may go to another server now: forget it quietly
            self._timer = None
            self._end()
        else:
            self._timer = self._loop.call_later(timeout - idle, self._idle_check)


class NatsServer:
    """One server of a policy's queue group on the hub; sessions are keyed by reply inbox."""

    def __init__(self, handler: ActionHandler, options: ServerOptions,
                 endpoint: NexusEndpoint) -> None:
        self.options = options
        self.endpoint = endpoint
        self.subject = serve_subject(endpoint.policy)
        self.queue = queue_group(endpoint.policy)
        self._handler = handler
        self._sessions: dict[str, _NatsSession] = {}
        self._client: Any = None
        self._subscription: Any = None
        self._loop = asyncio.get_running_loop()
        self._closed: asyncio.Future[None] = self._loop.create_future()
        self._closing: asyncio.Task | None = None
        self._outbox: list[tuple[str, bytes]] = []
        self.dropped = 0

    @property
    def address(self) -> str:
        """The hub URLs this server is connected to."""
        return self.endpoint.url

    @property
    def sessions(self) -> frozenset[ServerSession]:
        """The devices seen recently by this server."""
        return frozenset(self._sessions.values())

    def describe(self) -> dict[str, Any]:
        """What the ready line says about the listener."""
        return {"url": self.endpoint.url, "subject": self.subject, "queue": self.queue,
                "policy": self.endpoint.policy}

    async def start(self) -> None:
        """Connect to the hub and join the policy's queue group."""
        self._client = await open_nats(self.endpoint, name=f"server-{self.endpoint.policy}")
        try:
            self._subscription = await self._client.subscribe(
                self.subject, queue=self.queue, cb=self._on_message,
                pending_msgs_limit=65536)
            await self._client.flush(timeout=self.endpoint.connect_timeout)
        except BaseException:
            await self._client.close()
            raise

    def close(self) -> None:
        """Leave the queue group (answering what has arrived) and disconnect."""
        if self._closing is None:
            self._closing = self._loop.create_task(self._shutdown())

    async def _shutdown(self) -> None:
        try:
            if self._client is not None and not self._client.is_closed:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self._subscription.drain(), 2.0)
                deadline = time.monotonic() + 1.0
                while any(s.inflight for s in self._sessions.values()) and \
                        time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                for session in list(self._sessions.values()):
                    session.connection_lost()
                    self._forget(session)
                outbox, self._outbox = self._outbox, []
                await self._publish_all(self._client, outbox)
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(self._client.close(), 2.0)
        finally:
            if not self._closed.done():
                self._closed.set_result(None)

    async def wait_closed(self) -> None:
        """Wait until the hub connection is closed."""
        await self._closed

    async def __aenter__(self) -> NatsServer:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()
        await self.wait_closed()

    def _publish(self, reply: str, data: bytes | bytearray) -> None:
        # Answers of one loop iteration leave in one task, in order (not one task each).
        self._outbox.append((reply, bytes(data)))
        if len(self._outbox) == 1:
            self._loop.call_soon(self._send_outbox)

    def _send_outbox(self) -> None:
        outbox, self._outbox = self._outbox, []
        client = self._client
        if outbox and client is not None and not client.is_closed:
            self._loop.create_task(self._publish_all(client, outbox))

    @staticmethod
    async def _publish_all(client: Any, outbox: list[tuple[str, bytes]]) -> None:
        with contextlib.suppress(Exception):  # the hub connection closed meanwhile
            for reply, data in outbox:
                await client.publish(reply, data)

    async def _on_message(self, msg: Any) -> None:
        t_recv_ns = time.monotonic_ns()
        device = msg.subject.rsplit(".", 1)[-1]
        reply = msg.reply or ""
        if not reply.startswith(f"{INBOX_ROOT}.{device}.{self.endpoint.policy}."):
            # nowhere to answer, somebody else's inbox, or another policy's (which the hub
            # would refuse this server anyway): ignore it
            self.dropped += 1
            log.debug("dropping a message on %s with reply %r", msg.subject, reply)
            return
        session = self._sessions.get(reply)
        try:
            packet = decode_datagram(msg.data, self.options.max_payload)
        except ProtocolError as exc:
            if session is not None:
                session.fail(exc.code, str(exc))
            else:
                self._publish(reply, encode(Error(exc.code, str(exc))))
            return
        if type(packet) is Hello:
            if session is not None:  # a new handshake on the same inbox starts over
                session.connection_lost()
                self._forget(session)
            self._hello(packet, device, reply)
            return
        if session is None:
            session = self._open(device, reply)
        elif type(packet) is Data and session.inflight >= self.options.max_inflight:
            self.dropped += 1
            return
        session.handle(packet, t_recv_ns)

    def _hello(self, hello: Hello, device: str, reply: str) -> None:
        if hello.stage != HelloStage.CLIENT_HELLO:
            answer: Any = Error(ErrorCode.UNEXPECTED_PACKET,
                                f"HELLO {hello.stage.name}: over the hub only CLIENT_HELLO is "
                                f"sent (the hub authenticates the device)")
        elif hello.version != PROTOCOL_VERSION:
            answer = Error(ErrorCode.UNSUPPORTED_VERSION,
                           f"protocol version {hello.version} is not supported (server speaks "
                           f"{PROTOCOL_VERSION})")
        elif hello.device_id != device:
            answer = Error(ErrorCode.AUTH_FAILED,
                           f"device id {hello.device_id!r} differs from the hub's {device!r}")
        else:
            try:
                bundle = BundleClaim.from_token(hello.token)
            except ProtocolError as exc:
                answer = Error(exc.code, str(exc))
            else:
                answer = self._admit(device, bundle) or Hello(HelloStage.ACCEPT, device)
        self._publish(reply, encode(answer))

    def _admit(self, device: str, bundle: BundleClaim | None) -> Error | None:
        """``options.admit``'s refusal of the device, or None to accept it."""
        if self.options.admit is None:
            return None
        try:
            return self.options.admit(device, f"nats:{device}", bundle)
        except Exception:
            log.exception("admission check failed for nats:%s", device)
            return Error(ErrorCode.INTERNAL, "admission check failed")

    def _open(self, device: str, reply: str) -> _NatsSession:
        def write(data: bytes | bytearray) -> None:
            self._publish(reply, data)

        def forget() -> None:
            self._forget(session)

        session = _NatsSession(peer=f"nats:{device}", handler=self._handler,
                               authenticator=None, options=self.options, write=write,
                               close_transport=forget)
        session.accept_authenticated(device)
        self._sessions[reply] = session
        return session

    def _forget(self, session: _NatsSession) -> None:
        for reply, known in list(self._sessions.items()):
            if known is session:
                del self._sessions[reply]
                if self.options.on_session_closed is not None:
                    self.options.on_session_closed(session)


async def serve_nats(endpoint: NexusEndpoint, handler: ActionHandler, *,
                     options: ServerOptions = DEFAULT_NATS_OPTIONS) -> NatsServer:
    """Serve ``handler`` to the devices of ``endpoint.policy`` through the hub."""
    if options.idle_timeout is None:
        options = replace(options, idle_timeout=DEFAULT_NATS_OPTIONS.idle_timeout)
    server = NatsServer(handler, options, endpoint)
    await server.start()
    return server
