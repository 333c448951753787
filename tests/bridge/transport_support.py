"""A plug-in transport for the registry tests: TCP underneath, every connect and listen
recorded, registered for the length of a ``with`` block."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from bridge import connect_tcp, serve_tcp, transports
from bridge.transports import Endpoint, Transport, register_transport

PLUGIN = "loop"


@contextlib.contextmanager
def plugin_transport(name: str = PLUGIN) -> Iterator[list[tuple]]:
    """Register the plug-in ``name``; yields the list of ("connect"|"listen", ...) calls."""
    calls: list[tuple] = []

    async def client(e: Endpoint, *, device_id: str, key: bytes | None):
        calls.append(("connect", e.host, e.port, device_id))
        return await connect_tcp(e.host, e.port, device_id=device_id, key=key)

    async def server(e: Endpoint, handler, *, keys, options):
        calls.append(("listen", e.host, e.port, options))
        return await serve_tcp(e.host, e.port, handler, keys=keys, options=options)

    assert name not in transports.TRANSPORTS
    register_transport(Transport(name, client, server, doc="test plug-in over TCP"))
    try:
        yield calls
    finally:
        del transports.TRANSPORTS[name]
