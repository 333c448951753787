"""The transport registry: each scheme's client (connect) and server (listen), by name.

:data:`TRANSPORTS` maps a scheme name to a :class:`Transport`: ``tcp``, ``udp``, ``unix``
and ``nexus`` (through a NATS hub, ``bridge.nats_transport``) are built in, and
:func:`register_transport` adds (or replaces) one, a plug-in. Everything that picks a
transport by name looks it up here with :func:`get_transport` (one error line naming the
field, the value and the known names), and every choice list of transport names is a live
view of the registry (:func:`transport_names`), so a registered plug-in is a valid
``--transport`` and ``[server] transport`` as soon as it is registered.

Both sides address their peer with one :class:`Endpoint`; a transport reads the fields its
``reaches`` says (host and port, a socket path, or a hub) and refuses an endpoint that lacks
them (:meth:`Transport.check`).
"""

from __future__ import annotations

import ssl
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .client import Connection, connect_tcp, connect_unix
from .nats_transport import DEFAULT_NATS_OPTIONS
from .packets import BundleClaim
from .registry import Names
from .server import serve_tcp, serve_unix
from .session import DEFAULT_OPTIONS, ActionHandler, ServerOptions
from .udp import DEFAULT_UDP_OPTIONS, connect_udp, serve_udp

REACHES = ("host", "path", "hub")
"""What an endpoint gives a transport: ``host`` and ``port``; a Unix socket ``path``; or a
``hub`` (a ``bridge.nats_transport.NexusEndpoint``), which authenticates the devices."""


@dataclass(frozen=True)
class Endpoint:
    """Where a client connects or a server listens; each transport reads its own fields."""

    host: str = "127.0.0.1"
    port: int = 0
    path: str | None = None
    """``reaches = "path"``: the Unix socket."""
    hub: Any = None
    """``reaches = "hub"``: a ``bridge.nats_transport.NexusEndpoint``."""
    ssl_context: ssl.SSLContext | None = None
    """TLS (a client or a server context), for a transport with ``tls``."""
    server_hostname: str | None = None
    """Client TLS: the name to check the server's certificate against."""
    handshake_timeout_s: float | None = None
    """Client: seconds each HELLO attempt waits (None: the transport's default)."""
    handshake_attempts: int | None = None
    """Client, datagram transports: HELLO attempts before giving up (None: the default)."""
    bundle: BundleClaim | None = None
    """Client: the encoder bundle its CLIENT_HELLO announces (None: none; docs/protocol.md)."""


Client = Callable[..., Awaitable[Connection]]
"""``client(endpoint, *, device_id, key)``: an authenticated ``bridge.Connection``."""
Listener = Callable[..., Awaitable[Any]]
"""``server(endpoint, handler, *, keys, options)``: a started server (``close``,
``wait_closed``, ``address``)."""


@dataclass(frozen=True)
class Transport:
    """One scheme: how a client connects and how a server listens.

    ``options`` are the server's session defaults (``bridge.ServerOptions``); ``tls`` says
    whether it carries TLS (``Endpoint.ssl_context``); ``keys`` whether peers authenticate
    with device keys (``bridge.auth``; False where the hub does)."""

    name: str
    client: Client
    server: Listener
    reaches: str = "host"
    tls: bool = False
    keys: bool = True
    options: ServerOptions = field(default=DEFAULT_OPTIONS)
    doc: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"transport name = {self.name!r}: expected a non-empty string")
        if self.reaches not in REACHES:
            raise ValueError(f"transport {self.name!r}: reaches = {self.reaches!r}: must be "
                             f"one of {', '.join(REACHES)}")

    def check(self, endpoint: Endpoint) -> None:
        """ValueError (one line) for an endpoint this transport cannot use."""
        if endpoint.ssl_context is not None and not self.tls:
            raise ValueError(f"transport = {self.name!r}: TLS needs a stream transport "
                             f"({', '.join(transport_names(tls=True))})")
        if self.reaches == "path" and not endpoint.path:
            raise ValueError(f"transport = {self.name!r} needs a socket path")
        if self.reaches == "hub" and endpoint.hub is None:
            raise ValueError(f"transport = {self.name!r} needs the hub (a NexusEndpoint)")

    async def connect(self, endpoint: Endpoint, *, device_id: str,
                      key: bytes | None) -> Connection:
        """Connect to ``endpoint`` and authenticate as ``device_id``."""
        self.check(endpoint)
        return await self.client(endpoint, device_id=device_id, key=key)

    async def listen(self, endpoint: Endpoint, handler: ActionHandler, *,
                     keys: Mapping[str, bytes] | None = None,
                     options: ServerOptions | None = None) -> Any:
        """Serve ``handler`` at ``endpoint``; ``options`` None: this transport's defaults."""
        self.check(endpoint)
        return await self.server(endpoint, handler, keys=keys,
                                 options=self.options if options is None else options)


TRANSPORTS: dict[str, Transport] = {}
"""Scheme name -> transport, in registration order (the order of choice lists)."""


def register_transport(transport: Transport) -> Transport:
    """Add (or replace) ``transport`` under its name; returns it."""
    if not isinstance(transport, Transport):
        raise TypeError(f"register_transport: expected a Transport, got {transport!r}")
    TRANSPORTS[transport.name] = transport
    return transport


def transport_names(*, reaches: Iterable[str] | None = None,
                    tls: bool | None = None) -> Names:
    """The registered names (those that reach one of ``reaches``, and carry TLS or not),
    as a live list: a name registered later is in it."""
    wanted = None if reaches is None else tuple(reaches)
    return Names(lambda: [name for name, t in TRANSPORTS.items()
                          if (wanted is None or t.reaches in wanted)
                          and (tls is None or t.tls == tls)])


def get_transport(name: str, what: str = "transport",
                  among: Iterable[str] | None = None) -> Transport:
    """The transport ``name`` (one of ``among``, default every registered one); otherwise
    ValueError: ``{what} = 'name': must be one of ...``."""
    known = tuple(TRANSPORTS if among is None else among)
    if name not in known or name not in TRANSPORTS:
        raise ValueError(f"{what} = {name!r}: must be one of {', '.join(known)}")
    return TRANSPORTS[name]


# --- the built-in schemes ---------------------------------------------------------------
def _handshake(e: Endpoint, *, attempts: bool = False) -> dict[str, Any]:
    """The endpoint's handshake settings that override a client's defaults."""
    out: dict[str, Any] = {}
    if e.handshake_timeout_s is not None:
        out["timeout"] = e.handshake_timeout_s
    if attempts and e.handshake_attempts is not None:
        out["attempts"] = e.handshake_attempts
    return out


async def _tcp_client(e: Endpoint, *, device_id: str, key: bytes | None) -> Connection:
    return await connect_tcp(e.host, e.port, device_id=device_id, key=key,
                             ssl_context=e.ssl_context, server_hostname=e.server_hostname,
                             bundle=e.bundle, **_handshake(e))


async def _tcp_server(e: Endpoint, handler: ActionHandler, *, keys: Mapping[str, bytes] | None,
                      options: ServerOptions) -> Any:
    return await serve_tcp(e.host, e.port, handler, keys=keys, options=options,
                           ssl_context=e.ssl_context)


async def _udp_client(e: Endpoint, *, device_id: str, key: bytes | None) -> Connection:
    return await connect_udp(e.host, e.port, device_id=device_id, key=key, bundle=e.bundle,
                             **_handshake(e, attempts=True))


async def _udp_server(e: Endpoint, handler: ActionHandler, *, keys: Mapping[str, bytes] | None,
                      options: ServerOptions) -> Any:
    return await serve_udp(e.host, e.port, handler, keys=keys, options=options)


async def _unix_client(e: Endpoint, *, device_id: str, key: bytes | None) -> Connection:
    assert e.path is not None
    return await connect_unix(e.path, device_id=device_id, key=key, ssl_context=e.ssl_context,
                              server_hostname=e.server_hostname, bundle=e.bundle)


async def _unix_server(e: Endpoint, handler: ActionHandler, *,
                       keys: Mapping[str, bytes] | None, options: ServerOptions) -> Any:
    assert e.path is not None
    return await serve_unix(e.path, handler, keys=keys, options=options,
                            ssl_context=e.ssl_context)


async def _nexus_client(e: Endpoint, *, device_id: str, key: bytes | None) -> Connection:
    from .nats_transport import connect_nats

    return await connect_nats(e.hub, device_id=device_id, bundle=e.bundle)  # hub authenticates


async def _nexus_server(e: Endpoint, handler: ActionHandler, *,
                        keys: Mapping[str, bytes] | None, options: ServerOptions) -> Any:
    from .nats_transport import serve_nats

    return await serve_nats(e.hub, handler, options=options)


register_transport(Transport("tcp", _tcp_client, _tcp_server, tls=True,
                             doc="TCP to host:port, optionally TLS"))
register_transport(Transport("udp", _udp_client, _udp_server, options=DEFAULT_UDP_OPTIONS,
                             doc="one packet per datagram to host:port"))
register_transport(Transport("unix", _unix_client, _unix_server, reaches="path", tls=True,
                             doc="a Unix domain socket at a path, optionally TLS"))
register_transport(Transport("nexus", _nexus_client, _nexus_server, reaches="hub",
                             keys=False, options=DEFAULT_NATS_OPTIONS,
                             doc="NATS messages through a NEXUS hub"))
