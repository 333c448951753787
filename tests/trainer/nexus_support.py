"""What the NEXUS tests share: a hub in a temporary directory with registered users and a
`PolicyServer` on the hub in a thread of its own (the `pinfactory serve --handler graph`
processes serve `tests.trainer.graph_helpers.GRAPH`)."""

from __future__ import annotations

import asyncio
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from bridge.nats_transport import NexusEndpoint
from trainer.library.serve.handler import Handler
from trainer.library.serve.policy_server import PolicyServer
from trainer.services.nexus.hub import Hub, HubConfig

ROOT = Path(__file__).resolve().parents[2]
NEEDS_NATS = pytest.mark.skipif(
    shutil.which("nats-server") is None and not Path("/usr/sbin/nats-server").exists(),
    reason="nats-server (Debian package) is not installed")


def make_hub(directory: Path, *, nodes: int = 1, tls: bool = False,
             devices: tuple[str, ...] = ("pi-01",),
             servers: tuple[str, ...] = ("desk",)) -> Hub:
    """A hub (not started) on free loopback ports; ``hub.seeds`` maps user to seed file."""
    hub = Hub(HubConfig(dir=str(directory), port=0, cluster_port=0, monitor_port=0,
                        nodes=nodes, tls=tls))
    hub.seeds = {name: hub.add_device(name) for name in devices}
    hub.seeds |= {name: hub.add_server(name, "default") for name in servers}
    return hub


def endpoint(hub: Hub, who: str, urls: list[str] | None = None) -> NexusEndpoint:
    """``who``'s endpoint on the hub (on ``urls`` only, when given)."""
    ca = str(hub.ca_file) if hub.ca_file else None
    return NexusEndpoint(tuple(urls or hub.urls), "default", str(hub.seeds[who]), ca,
                         connect_timeout=3)


class Chord(Handler):
    """Answers every DATA with the chord (1, 1, 1) and counts what it answered."""

    kind = "chord"

    def __init__(self) -> None:
        self.answered = 0

    def handle(self, session, data):
        self.answered += 1
        return np.array([1, 1, 1])


class NexusServerThread:
    """A `PolicyServer` serving ``handler`` through the hub, on its own event loop thread."""

    def __init__(self, nexus: NexusEndpoint, handler: Handler) -> None:
        self.handler = handler
        self.policy = PolicyServer(handler)
        self.loop = asyncio.new_event_loop()
        started = threading.Event()
        self.error: BaseException | None = None

        async def start() -> None:
            try:
                self.listener = await self.policy.listen("nexus", nexus=nexus)
            except BaseException as exc:  # reported to the caller
                self.error = exc
            started.set()

        self.thread = threading.Thread(target=lambda: (self.loop.run_until_complete(start()),
                                                       self.loop.run_forever()), daemon=True)
        self.thread.start()
        started.wait(15)
        if self.error is not None:
            self.stop()
            raise self.error

    def stop(self) -> None:
        async def close() -> None:
            if getattr(self, "listener", None) is not None:
                self.listener.close()
                await self.listener.wait_closed()

        if self.thread.is_alive():
            asyncio.run_coroutine_threadsafe(close(), self.loop).result(10)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)

    def __enter__(self) -> NexusServerThread:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
