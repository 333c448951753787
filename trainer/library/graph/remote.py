"""Remote units: a unit behind the bridge, and the server handler hosting units for callers.

The engine is synchronous; bridge connections are asyncio. ``LoopThread`` runs one event loop
in a daemon thread and the engine waits on it with a deadline. DATA ``stream_id`` is the
remote unit's config position, so one server can host several units
(``pinfactory serve CONFIG --handler graph --units a,b`` runs ``UnitHandler``).

On the wire an observation is a uint8 image (H, W, C) as a FeatureMap (C, H, W) with scale
1.0, or any numeric vector as a ``bridge.Vector`` (float32). A decision is a MULTI_DISCRETE
action ``[kind, arg]``: ``[0, a]`` act with discrete action ``a``, ``[1, i]`` delegate to the
unit at config position ``i``, ``[2, 0]`` return.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import threading
import time
from collections.abc import Coroutine, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bridge import Action, Connection, Data, FeatureMap, Observation, Vector, connect_tcp
from trainer.library.graph.decision import Context, Decision
from trainer.library.graph.graph_errors import DeadlineMissed, GraphRuntimeError
from trainer.library.graph.graph_spec import GraphSpec
from trainer.library.graph.units import Unit
from trainer.library.serve.handler import Handler, Session

ACT, DELEGATE, RETURN = 0, 1, 2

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
        data = Data(self.stream_id, next(self._seq), observation_body(obs))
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


class UnitHandler(Handler):
    """Server handler: each DATA on stream ``i`` goes to the hosted unit at position ``i``.

    Remote units decide from the observation alone; the caller's engine keeps the call stack
    and the commitment bounds.
    """

    kind = "graph"

    def __init__(self, spec: GraphSpec, units: Mapping[str, Unit]) -> None:
        self.spec = spec
        self._by_stream = {spec.index(name): unit for name, unit in units.items()}
        self.decisions = 0

    @classmethod
    def load(cls, config: str | Path, names: list[str],
             trust_pickle: bool = False) -> UnitHandler:
        """Build the units ``names`` of the graph config at ``config`` (SB3 ``.zip`` files,
        pickles, only with ``trust_pickle``)."""
        from trainer.library.graph.build import build_unit
        from trainer.library.graph.graph_config import load_config

        cfg = load_config(config)
        for name in names:
            if name not in cfg.spec.units:
                raise ValueError(f"--units: {name!r} is not a unit of {config} "
                                 f"(units: {', '.join(cfg.spec.units)})")
        if not names:
            raise ValueError("--units: name at least one unit to host")
        return cls(cfg.spec, {n: build_unit(cfg.spec.units[n], cfg.base_dir,
                                            trust_pickle=trust_pickle) for n in names})

    def handle(self, session: Session, data: Data) -> np.ndarray:
        unit = self._by_stream.get(data.stream_id)
        if unit is None:
            raise ValueError(f"stream_id={data.stream_id} names no served unit "
                             f"(served: {sorted(self._by_stream)})")
        name = unit.name
        ctx = Context(unit=name, step=data.seq, k=0, depth=0, caller=None,
                      successors=self.spec.units[name].edges, can_return=True,
                      can_delegate=True)
        decision = unit.decide(observation_of(data.body), ctx)
        self.decisions += 1
        return encode_decision(decision, self.spec)

    def describe(self) -> dict[str, Any]:
        return {"units": [u.name for u in self._by_stream.values()]}

    def summary(self) -> dict[str, Any]:
        return {"decisions": self.decisions}


def observation_body(obs: Any) -> Observation:
    """One observation as a DATA body: uint8 (H, W, C) images as FeatureMap, else Vector."""
    arr = np.asarray(obs)
    if arr.dtype == np.uint8 and arr.ndim == 3:
        return FeatureMap(np.ascontiguousarray(arr.transpose(2, 0, 1)), 1.0)
    if arr.dtype.kind in "biuf":
        return Vector(arr)
    raise ValueError(f"observation dtype={arr.dtype} shape={arr.shape} has no wire encoding "
                     "(uint8 (H, W, C) images or numeric vectors)")


def observation_of(body: Observation) -> np.ndarray:
    """The observation ``observation_body`` wrapped (vectors come back 1-D float32)."""
    if isinstance(body, Vector):
        return body.data
    if isinstance(body, FeatureMap):
        return np.ascontiguousarray(body.data.transpose(1, 2, 0))
    raise ValueError(f"observation body {type(body).__name__} is not a FeatureMap or Vector")


def encode_decision(decision: Decision, spec: GraphSpec) -> np.ndarray:
    """A Decision as the ``[kind, arg]`` int64 vector."""
    if decision.kind == "act":
        value = np.asarray(decision.action)
        if value.size != 1 or value.dtype.kind not in "iu":
            raise ValueError(f"action={decision.action!r} is not one discrete action")
        return np.array([ACT, int(value.reshape(()))], dtype=np.int64)
    if decision.kind == "delegate":
        return np.array([DELEGATE, spec.index(decision.target)], dtype=np.int64)
    return np.array([RETURN, 0], dtype=np.int64)


def decode_decision(value: Any, spec: GraphSpec) -> Decision:
    """Inverse of ``encode_decision``; ValueError naming the field for a malformed value."""
    arr = np.asarray(value)
    if arr.shape != (2,):
        raise ValueError(f"decision shape={arr.shape} is not (2,) [kind, arg]")
    kind, arg = int(arr[0]), int(arr[1])
    if kind == ACT:
        return Decision.act(arg)
    if kind == DELEGATE:
        return Decision.delegate(spec.name_at(arg))
    if kind == RETURN:
        return Decision.ret()
    raise ValueError(f"decision kind={kind} is not one of 0 (act), 1 (delegate), 2 (return)")
