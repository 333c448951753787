"""LatencyTracer: per-packet latency from bridge timestamps, written as replayable traces.

Fed every DATA the edge sends and every ACTION it receives, the tracer measures:

- **uplink** (observations), per DATA: ``t_recv_ns - t_send_ns`` from the first ACTION that
  echoes it; a DATA never echoed is recorded as lost;
- **downlink** (actions), per ACTION: arrival time minus ``t_reply_ns``;
- **round trip**, per ACTION: arrival minus ``t_send_ns`` less the server's own time
  ``t_reply_ns - t_recv_ns`` (needs no shared clock).

One-way latencies compare the two peers' monotonic clocks, which is exact when they share one
(loopback, network namespaces on one host). Without a shared clock (``shared_clock=False``)
each one-way latency is estimated as half the network round trip. Lost ACTIONs cannot be told
from ones never sent, so downlink records are all deliveries.

``write`` produces ``uplink.jsonl`` and ``downlink.jsonl`` in the ``trainer.library.net.trace``
format; ``trace_edge`` turns them back into an ``EdgeModel`` that either shim replays.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bridge import Action, Data
from trainer.library.net.models import EdgeModel
from trainer.library.net.trace import ReplayMode, TraceRecord, trace_link, write_trace

_MS = 1e-6


class LatencyTracer:
    """Collects per-packet latencies from the edge side of a bridge session."""

    def __init__(self, shared_clock: bool = True) -> None:
        self.shared_clock = shared_clock
        self._sent: dict[tuple[int, int], int] = {}  # (stream, seq) -> t_send_ns, in order
        self._uplink: dict[tuple[int, int], float] = {}
        self._downlink: list[tuple[int, float]] = []
        self._rtt: list[float] = []
        self._t0: int | None = None

    def data_sent(self, data: Data) -> None:
        """Record a DATA packet as it is sent."""
        if self._t0 is None:
            self._t0 = data.t_send_ns
        self._sent.setdefault((data.stream_id, data.seq), data.t_send_ns)

    def action_received(self, action: Action, t_arrival_ns: int) -> None:
        """Record an ACTION at its arrival (edge clock)."""
        server_ns = action.t_reply_ns - action.t_recv_ns
        rtt_ms = (t_arrival_ns - action.t_send_ns - server_ns) * _MS
        self._rtt.append(rtt_ms)
        if self.shared_clock:
            up = (action.t_recv_ns - action.t_send_ns) * _MS
            down = (t_arrival_ns - action.t_reply_ns) * _MS
        else:
            up = down = rtt_ms / 2
        self._uplink.setdefault((action.stream_id, action.seq), max(up, 0.0))
        self._downlink.append((action.t_reply_ns, max(down, 0.0)))

    def _t(self, t_ns: int) -> float:
        return (t_ns - (self._t0 or 0)) * _MS

    def uplink_records(self) -> list[TraceRecord]:
        """One record per DATA sent, in send order (lost if never echoed)."""
        out = []
        for key, t_send in self._sent.items():
            latency = self._uplink.get(key)
            out.append(TraceRecord(self._t(t_send), latency, latency is None))
        return out

    def downlink_records(self) -> list[TraceRecord]:
        """One record per ACTION received, in reply order."""
        return [TraceRecord(self._t(t), lat) for t, lat in sorted(self._downlink)]

    def round_trips_ms(self) -> np.ndarray:
        """Network round trip (both directions, server time excluded) per ACTION."""
        return np.asarray(self._rtt, dtype=float)

    def write(self, directory: str | os.PathLike[str]) -> tuple[Path, Path]:
        """Write ``uplink.jsonl`` and ``downlink.jsonl``; returns their paths."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        up, down = d / "uplink.jsonl", d / "downlink.jsonl"
        write_trace(up, self.uplink_records())
        write_trace(down, self.downlink_records())
        return up, down


def trace_edge(
    uplink: str | os.PathLike[str], downlink: str | os.PathLike[str],
    mode: ReplayMode = "replay",
) -> EdgeModel:
    """An ``EdgeModel`` replaying the two traces ``LatencyTracer.write`` produced."""
    return EdgeModel(uplink=trace_link(uplink, mode), downlink=trace_link(downlink, mode))
