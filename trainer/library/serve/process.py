"""The body of a server process: listen, say ready, serve until told to stop.

``serve_until_stopped`` runs one ``PolicyServer`` on one transport, prints the ready line
(``trainer.library.serve.launcher.announce_ready``) once it listens, and serves until SIGTERM or
SIGINT, or, with ``until_eof``, until its standard input closes (the parent that started it
went away). It then closes the listener, says BYE to every peer and writes a last metrics
summary.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import ssl
import sys
from collections.abc import Mapping
from typing import Any

from trainer.library.serve.launcher import announce_ready
from trainer.library.serve.policy_server import PolicyServer

log = logging.getLogger(__name__)


async def serve_until_stopped(server: PolicyServer, transport: str = "tcp",
                              host: str = "127.0.0.1", port: int = 0, *,
                              path: str | None = None, keys: Mapping[str, bytes] | None = None,
                              ssl_context: ssl.SSLContext | None = None,
                              until_eof: bool = False, nexus: Any = None) -> dict[str, Any]:
    """Serve until stopped; returns the ready record it printed."""
    listener = await server.listen(transport, host, port, path=path, keys=keys,
                                   ssl_context=ssl_context, nexus=nexus)
    loop = asyncio.get_running_loop()
    stop = loop.create_future()

    def request_stop(*_: object) -> None:
        if not stop.done():
            stop.set_result(None)

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, request_stop)
    if until_eof:
        loop.add_reader(sys.stdin.fileno(),
                        lambda: sys.stdin.buffer.read1(4096) or request_stop())
    if transport == "nexus":  # the hub authenticates; TLS is the hub URL's
        address = listener.address
        ready = announce_ready(transport, address, handler=server.handler.kind, auth=True,
                               tls=address.startswith("tls://") or nexus.ca_file is not None,
                               **listener.describe(), **server.handler.describe())
    else:
        address = path if transport == "unix" else tuple(listener.address[:2])
        ready = announce_ready(transport, address, handler=server.handler.kind,
                               auth=keys is not None, tls=ssl_context is not None,
                               **server.handler.describe())
    where = address if isinstance(address, str) else f"{address[0]}:{address[1]}"
    batching = (f", max batch {server.batcher.max_batch}, max delay "
                f"{server.batcher.max_delay_s * 1e3:g} ms" if server.batcher else "")
    what = ", ".join(f"{k} {v}" for k, v in server.handler.describe().items())
    log.info("serving %s (%s) on %s %s%s", server.handler.kind, what, transport, where, batching)
    try:
        await stop
    finally:
        # The signal handlers stay until the loop closes: a second SIGTERM during shutdown
        # is one more request to stop, not a kill.
        if until_eof:
            loop.remove_reader(sys.stdin.fileno())
        listener.close()
        await listener.wait_closed()
        server.close()
        m = server.metrics
        log.info("stopped serving on %s %s: %d requests from %d sessions, %d rejected",
                 transport, where, m.requests, m.sessions_opened, m.rejected)
    return ready
