"""`PolicyServer`: one session per device, dynamic batching across devices, JSON-lines metrics.

In split mode a DATA packet carries the device's uint8 feature map; in server-only mode (the
baseline) it carries the raw captured window, which the server preprocesses, stacks per session
and runs through the whole network.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

from bridge import ErrorCode, FeatureMap, Frame, ServerSession
from bridge.packets import Data
from shaders.preprocess import preprocess_frame
from trainer.serve.batcher import BatchRecord, DynamicBatcher
from trainer.serve.heads import PolicyHead

log = logging.getLogger(__name__)
MODES = ("split", "server-only")


@dataclass
class SessionState:
    """Per-device state kept between decisions."""

    device_id: str | None
    frames: deque = field(default_factory=deque)
    decisions: int = 0


@dataclass
class ServerMetrics:
    requests: int = 0
    rejected: int = 0
    batches: int = 0
    batch_sizes: list[int] = field(default_factory=list)
    queue_ms: list[float] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    preprocess_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def p(values: list[float], q: float) -> float | None:
            return round(float(np.percentile(values, q)), 4) if values else None

        return {"type": "summary", "requests": self.requests, "rejected": self.rejected,
                "batches": self.batches,
                "batch_size_mean": float(np.mean(self.batch_sizes)) if self.batch_sizes else 0,
                "queue_ms_p50": p(self.queue_ms, 50), "queue_ms_p95": p(self.queue_ms, 95),
                "compute_ms_p50": p(self.compute_ms, 50), "compute_ms_p95": p(self.compute_ms, 95),
                "preprocess_ms_p50": p(self.preprocess_ms, 50)}


class PolicyServer:
    """Answers DATA with ACTION for many devices at once; use `handle` as the bridge handler."""

    def __init__(self, head: PolicyHead, mode: str = "split", max_batch: int = 64,
                 max_delay_s: float = 0.002, metrics_out: TextIO | None = None,
                 metrics_interval_s: float = 1.0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
        self.head = head
        self.mode = mode
        self.metrics = ServerMetrics()
        # Keyed by the session itself; `forget` (wired to ServerOptions.on_session_closed)
        # drops a device's state when its connection ends.
        self.sessions: dict[ServerSession, SessionState] = {}
        self._metrics_out = metrics_out
        self._metrics_interval = metrics_interval_s
        self._last_summary = time.monotonic()
        run = self._run_features if mode == "split" else self._run_observations
        self.batcher = DynamicBatcher(run, max_batch, max_delay_s, on_batch=self._record_batch)

    # --- the bridge handler -------------------------------------------------------------
    async def handle(self, session: ServerSession, data: Data) -> Any:
        state = self.sessions.get(session)
        if state is None:
            state = self.sessions[session] = SessionState(session.device_id)
        try:
            item = self._input(state, data.body)
        except ValueError as exc:
            self.metrics.rejected += 1
            log.warning("rejecting %s: %s", session.peer, exc)
            session.fail(ErrorCode.MALFORMED, str(exc))
            return None
        self.metrics.requests += 1
        state.decisions += 1
        action = await self.batcher.submit(item)
        return action if isinstance(action, np.ndarray) and action.ndim else int(action)

    def _input(self, state: SessionState, body: Any) -> np.ndarray:
        if self.mode == "split":
            if not isinstance(body, FeatureMap):
                raise ValueError(f"observation: split mode takes feature maps, got "
                                 f"{type(body).__name__}")
            if tuple(body.data.shape) != self.head.feature_shape:
                raise ValueError(f"feature map shape {tuple(body.data.shape)} does not match "
                                 f"the policy's {self.head.feature_shape}")
            return body.data
        if not isinstance(body, Frame):
            raise ValueError(f"observation: server-only mode takes raw frames, got "
                             f"{type(body).__name__}")
        t0 = time.perf_counter()
        spec = self.head.spec
        rgba = preprocess_frame(body.data, spec.height, spec.width)
        frames = state.frames
        if not frames:
            frames.extend([rgba[..., :3]] * spec.frame_stack)
        else:
            frames.append(rgba[..., :3])
            while len(frames) > spec.frame_stack:
                frames.popleft()
        self.metrics.preprocess_ms.append((time.perf_counter() - t0) * 1e3)
        return np.concatenate(frames, axis=-1)

    def _run_features(self, items: list[np.ndarray]) -> list[Any]:
        return list(self.head.act_features(np.stack(items)))

    def _run_observations(self, items: list[np.ndarray]) -> list[Any]:
        return list(self.head.act_observations(np.stack(items)))

    def forget(self, session: ServerSession) -> None:
        self.sessions.pop(session, None)

    # --- metrics --------------------------------------------------------------------------
    def _record_batch(self, rec: BatchRecord) -> None:
        m = self.metrics
        m.batches += 1
        m.batch_sizes.append(rec.size)
        m.queue_ms.append(rec.queue_ms)
        m.compute_ms.append(rec.compute_ms)
        if self._metrics_out is None:
            return
        self._emit({"type": "batch", "t": time.time(), "size": rec.size,
                    "queue_ms": round(rec.queue_ms, 4), "compute_ms": round(rec.compute_ms, 4)})
        now = time.monotonic()
        if now - self._last_summary >= self._metrics_interval:
            self._last_summary = now
            self._emit({**self.metrics.summary(), "t": time.time(),
                        "sessions": len(self.sessions)})

    def _emit(self, record: dict) -> None:
        self._metrics_out.write(json.dumps(record) + "\n")
        self._metrics_out.flush()

    def close(self) -> None:
        self.batcher.close()
