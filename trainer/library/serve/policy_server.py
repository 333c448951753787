"""`PolicyServer`: sessions, batching, metrics and listening for any ``Handler``.

The server is the bridge's action handler (``handle``) for every transport. It keeps one
``Session`` per peer (opened on its first DATA, closed through ``on_session_closed``),
feeds a ``BatchHandler``'s items to a ``DynamicBatcher`` and calls a plain ``Handler``
directly, turns a handler's ``ValueError`` into ERROR MALFORMED for that peer only, and
writes metrics as JSON lines: one ``batch`` record per batch and a ``summary`` record at most
every ``metrics_interval_s`` and when it closes. ``listen`` starts a server of any transport
of the registry (``bridge.transports``: TCP, UDP, Unix, NEXUS or a plug-in) with or without
device keys (challenge-response on HELLO) and TLS.
"""

from __future__ import annotations

import json
import logging
import ssl
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

from bridge import (
    BundleClaim,
    Data,
    Endpoint,
    Error,
    ErrorCode,
    ServerOptions,
    ServerSession,
    get_transport,
)
from device.bounded import RingBuffer, RotatingWriter
from trainer.library.serve.batcher import BatchRecord, DynamicBatcher
from trainer.library.serve.handler import BatchHandler, Handler, Refused, Session

log = logging.getLogger(__name__)
WINDOW = 10_000
"""Latest batches kept for the percentiles of a summary."""


@dataclass
class ServerMetrics:
    """Counters since start, and the latest ``WINDOW`` batches for percentiles (fixed-size
    ring buffers, `device.bounded.RingBuffer`: exact percentiles over that window, and the same
    memory after a billion batches as after the first ``WINDOW``)."""

    requests: int = 0
    rejected: int = 0
    failed: int = 0
    sessions_opened: int = 0
    batches: int = 0
    batch_sizes: RingBuffer = field(default_factory=lambda: RingBuffer(WINDOW))
    queue_ms: RingBuffer = field(default_factory=lambda: RingBuffer(WINDOW))
    compute_ms: RingBuffer = field(default_factory=lambda: RingBuffer(WINDOW))

    def summary(self) -> dict[str, Any]:
        """The counters and batch percentiles as one JSON-serialisable record."""
        def p(values: RingBuffer, q: float) -> float | None:
            v = values.percentile(q)
            return None if v is None else round(v, 4)

        return {"type": "summary", "requests": self.requests, "rejected": self.rejected,
                "failed": self.failed, "sessions_opened": self.sessions_opened,
                "batches": self.batches,
                "batch_size_mean": (float(self.batch_sizes.values().mean())
                                    if self.batch_sizes else 0),
                "queue_ms_p50": p(self.queue_ms, 50), "queue_ms_p95": p(self.queue_ms, 95),
                "compute_ms_p50": p(self.compute_ms, 50), "compute_ms_p95": p(self.compute_ms, 95)}


class PolicyServer:
    """Serves ``handler`` to many peers; pass ``handle`` and ``options()`` to a bridge server.

    ``max_batch`` and ``max_delay_s`` configure the batcher of a ``BatchHandler`` (see
    ``trainer.library.serve.batcher``); a plain ``Handler`` is called once per packet.
    """

    def __init__(self, handler: Handler, *, max_batch: int = 64, max_delay_s: float = 0.002,
                 metrics_out: TextIO | RotatingWriter | None = None,
                 metrics_interval_s: float = 1.0,
                 max_unauthenticated: int | None = None,
                 max_unauthenticated_per_address: int | None = None,
                 name: str | None = None) -> None:
        """``max_unauthenticated`` (None: the bridge default, 256 at most a quarter of
        RLIMIT_NOFILE) and ``max_unauthenticated_per_address`` (None: 16) cap the sessions
        that have connected but not completed HELLO (``bridge.ServerOptions``); ``name``
        goes into every metrics summary as ``"server"`` (the host console's name for it)."""
        self.handler = handler
        self.name = name
        self._limits: dict[str, int] = {}
        if max_unauthenticated is not None:
            self._limits["max_unauthenticated"] = max_unauthenticated
        if max_unauthenticated_per_address is not None:
            self._limits["max_unauthenticated_per_address"] = max_unauthenticated_per_address
        self.metrics = ServerMetrics()
        self.sessions: dict[ServerSession, Session] = {}
        self.batcher: DynamicBatcher | None = None
        if isinstance(handler, BatchHandler):
            self.batcher = DynamicBatcher(handler.run_batch, max_batch, max_delay_s,
                                          on_batch=self._record_batch)
        self._metrics_out = metrics_out
        self._metrics_interval = metrics_interval_s
        self._last_summary = time.monotonic()

    # --- the bridge handler -------------------------------------------------------------
    def handle(self, bridge: ServerSession, data: Data) -> Any:
        """Bridge ``ActionHandler``: the action value, None, or an awaitable of one."""
        session = self.sessions.get(bridge)
        if session is None:
            session = self._open(bridge)
        session.requests += 1
        try:
            if self.batcher is not None:
                item = self.handler.prepare(session, data)  # type: ignore[attr-defined]
                self.metrics.requests += 1
                return self._await(session, self.batcher.submit(item, bridge))
            value = self.handler.handle(session, data)
        except ValueError as exc:
            self._reject(session, exc)
            return None
        except Exception as exc:
            self._failed(session, exc)
            return None
        self.metrics.requests += 1
        self._maybe_summary()
        return value

    async def _await(self, session: Session, pending: Any) -> Any:
        try:
            return await pending
        except Exception as exc:
            self._failed(session, exc)
            return None

    def _open(self, bridge: ServerSession) -> Session:
        session = Session(bridge)
        session.state = self.handler.open(session)
        self.sessions[bridge] = session
        self.metrics.sessions_opened += 1
        return session

    def forget(self, bridge: ServerSession) -> None:
        """The bridge session has ended (wire to ``ServerOptions.on_session_closed``)."""
        session = self.sessions.pop(bridge, None)
        if self.batcher is not None:
            self.batcher.forget(bridge)
        if session is not None:
            self.handler.close(session)

    def admit(self, device_id: str, peer: str, bundle: BundleClaim | None) -> Error | None:
        """Bridge admission check (``ServerOptions.admit``): the handler's ``admit`` refusal
        as ERROR BUNDLE_REFUSED, logged as a warning, or None to accept the peer."""
        check = getattr(self.handler, "admit", None)
        reason = check(device_id, peer, bundle) if check is not None else None
        if reason is None:
            return None
        self.metrics.rejected += 1
        log.warning("refusing %s (%s): %s", peer, device_id, reason)
        return Error(ErrorCode.BUNDLE_REFUSED, reason)

    def options(self, base: ServerOptions | None = None) -> ServerOptions:
        """``base`` (the transport's defaults if None) with this server's session hooks
        (admission, end) and its limits on unauthenticated sessions."""
        return replace(base or ServerOptions(), on_session_closed=self.forget, admit=self.admit,
                       **self._limits)

    def _reject(self, session: Session, exc: Exception) -> None:
        self.metrics.rejected += 1
        log.warning("rejecting %s (%s): %s", session.peer, session.device_id, exc)
        code = Refused.code if isinstance(exc, Refused) else ErrorCode.MALFORMED
        session.fail(code, str(exc))

    def _failed(self, session: Session, exc: Exception) -> None:
        self.metrics.failed += 1
        log.error("%s handler failed for %s (%s): %s: %s", self.handler.kind, session.peer,
                  session.device_id, type(exc).__name__, exc)
        session.fail(ErrorCode.INTERNAL,
                     f"{self.handler.kind} handler failed: {type(exc).__name__}: {exc}"[:500])

    # --- listening ------------------------------------------------------------------------
    async def listen(self, transport: str = "tcp", host: str = "127.0.0.1", port: int = 0, *,
                     path: str | None = None, keys: Mapping[str, bytes] | None = None,
                     ssl_context: ssl.SSLContext | None = None, nexus: Any = None) -> Any:
        """Start a bridge server for this policy server; returns it (``close`` to stop).

        ``transport`` names a scheme of the registry (``bridge.transports``): tcp, udp, unix
        (at ``path``), nexus (the policy's queue group on the hub ``nexus``, a
        ``bridge.nats_transport.NexusEndpoint``; the hub authenticates the devices) or a
        registered plug-in; ``keys`` None accepts any device.
        """
        scheme = get_transport(transport)
        endpoint = Endpoint(host, port, path=path, hub=nexus, ssl_context=ssl_context)
        return await scheme.listen(endpoint, self.handle, keys=keys,
                                   options=self.options(scheme.options))

    # --- metrics --------------------------------------------------------------------------
    def _record_batch(self, rec: BatchRecord) -> None:
        m = self.metrics
        m.batches += 1
        m.batch_sizes.append(rec.size)
        m.queue_ms.append(rec.queue_ms)
        m.compute_ms.append(rec.compute_ms)
        if self._metrics_out is not None:
            self._emit({"type": "batch", "t": time.time(), "size": rec.size,
                        "queue_ms": round(rec.queue_ms, 4),
                        "compute_ms": round(rec.compute_ms, 4)})
        self._maybe_summary()

    def summary(self) -> dict[str, Any]:
        """The metrics summary now, with the handler's own figures."""
        named = {"server": self.name} if self.name else {}
        return {**self.metrics.summary(), **named, "handler": self.handler.kind,
                **self.handler.summary(), "sessions": len(self.sessions), "t": time.time()}

    def _maybe_summary(self) -> None:
        if self._metrics_out is None:
            return
        now = time.monotonic()
        if now - self._last_summary >= self._metrics_interval:
            self._last_summary = now
            self._emit(self.summary())

    def _emit(self, record: dict) -> None:
        assert self._metrics_out is not None
        self._metrics_out.write(json.dumps(record) + "\n")
        self._metrics_out.flush()

    def close(self) -> None:
        """Stop batching; write a last summary."""
        if self.batcher is not None:
            self.batcher.close()
        if self._metrics_out is not None:
            self._emit(self.summary())
