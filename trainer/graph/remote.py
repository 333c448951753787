"""Remote units: a unit behind the bridge, and the server that hosts units for remote callers.

The engine is synchronous; bridge connections are asyncio. ``LoopThread`` runs one event loop
in a daemon thread and the engine waits on it with a deadline. DATA ``stream_id`` is the
remote unit's config position, so one server can host several units.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import threading
import time
from collections.abc import Coroutine, Mapping
from typing import Any

from bridge import Action, Connection, Data, Server, connect_tcp, serve_tcp
from trainer.graph.decision import Context, Decision
from trainer.graph.errors import DeadlineMissed, GraphRuntimeError
from trainer.graph.spec import GraphSpec
from trainer.graph.units import Unit
from trainer.graph.wire import decode_decision, decode_obs, encode_decision, encode_obs

NO_DEADLINE_LIMIT_S = 30.0
"""How long a remote unit without a deadline may take before the engine gives up."""


class LoopThread:
    """An asyncio event loop in a daemon thread; ``call`` runs a coroutine there and waits."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True,
                                        name="graph-bridge-loop")
        self._thread.start()

    def submit(self, coro: Coroutine[Any, Any, Any]) -> concurrent.futures.Future:
        """Schedule ``coro`` on the loop."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def call(self, coro: Coroutine[Any, Any, Any], timeout: float | None = None) -> Any:
        """Run ``coro`` on the loop and return its result (at most ``timeout`` seconds)."""
        return self.submit(coro).result(timeout)

    def close(self) -> None:
        """Stop the loop and join its thread."""
        if self.loop.is_running():
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5.0)
        if not self.loop.is_running():
            self.loop.close()

    def __enter__(self) -> LoopThread:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RemoteUnit:
    """A unit whose decisions come over a bridge connection.

    ``decide`` sends the observation as DATA and waits for the ACTION, at most ``deadline_s``
    (DeadlineMissed after that; the engine then falls back). ``round_trips_s`` keeps every
    answered request's round trip; ``misses`` counts deadlines missed.
    """

    def __init__(self, name: str, spec: GraphSpec, loop: LoopThread, *,
                 deadline_s: float | None = None) -> None:
        self.name = name
        self.spec = spec
        self.deadline_s = deadline_s
        self.stream_id = spec.index(name)
        self.round_trips_s: list[float] = []
        self.misses = 0
        self._loop = loop
        self._seq = itertools.count()
        self._conn: Connection | None = None
        self._drain: concurrent.futures.Future | None = None

    def connect(self, host: str, port: int, *, device_id: str = "graph",
                key: bytes | None = None) -> RemoteUnit:
        """Open the bridge connection (``key=None`` for an open server)."""
        self._conn = self._loop.call(connect_tcp(host, port, device_id=device_id, key=key), 15.0)
        self._drain = self._loop.submit(_discard_late(self._conn))
        return self

    def decide(self, obs: Any, ctx: Context) -> Decision:
        if self._conn is None:
            raise GraphRuntimeError(f"remote unit {self.name!r} is not connected")
        data = Data(self.stream_id, next(self._seq), encode_obs(obs))
        timeout = self.deadline_s
        t0 = time.perf_counter()
        future = self._loop.submit(self._conn.request(data, timeout))
        try:
            action: Action = future.result(NO_DEADLINE_LIMIT_S if timeout is None
                                           else timeout + 1.0)
        except (TimeoutError, concurrent.futures.TimeoutError):
            future.cancel()
            if timeout is None:
                raise GraphRuntimeError(f"remote unit {self.name!r} gave no answer within "
                                        f"{NO_DEADLINE_LIMIT_S} s") from None
            self.misses += 1
            raise DeadlineMissed(self.name, timeout, time.perf_counter() - t0) from None
        self.round_trips_s.append(time.perf_counter() - t0)
        return decode_decision(action.value, self.spec)

    def close(self) -> None:
        """Say BYE and close the connection."""
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._loop.call(self._conn.close("done"), 5.0)
            if self._drain is not None:
                self._drain.cancel()
            self._conn = None


async def _discard_late(conn: Connection) -> None:
    """Consume packets nobody waits for (ACTIONs that arrived after their deadline)."""
    with contextlib.suppress(Exception):
        while True:
            await conn.recv()


async def serve_units(spec: GraphSpec, units: Mapping[str, Unit], host: str = "127.0.0.1",
                      port: int = 0) -> Server:
    """Serve ``units`` over TCP: each DATA on stream ``i`` goes to the unit at position ``i``.

    Remote units decide from the observation alone; the caller's engine keeps the call stack
    and the commitment bounds.
    """
    by_stream = {spec.index(name): unit for name, unit in units.items()}

    def handle(session: Any, data: Data) -> Any:
        unit = by_stream.get(data.stream_id)
        if unit is None:
            raise ValueError(f"stream_id={data.stream_id} names no served unit "
                             f"(served: {sorted(by_stream)})")
        name = unit.name
        ctx = Context(unit=name, step=data.seq, k=0, depth=0, caller=None,
                      successors=spec.units[name].edges, can_return=True, can_delegate=True)
        return encode_decision(unit.decide(decode_obs(data.body), ctx), spec)

    return await serve_tcp(host, port, handle, keys=None)
