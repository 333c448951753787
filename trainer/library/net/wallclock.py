"""A wall-clock bump in the wire: an asyncio TCP or UDP forwarder that applies an ``EdgeModel``.

Clients connect to the shim's listening address; each client flow is forwarded to ``target``.
Client -> target is the **uplink** (the edge device sending observations), target -> client
the **downlink**. Every direction of every flow gets its own ``Transmitter`` (seeded in flow
order from the shim's seed) and hands packets to the event loop's timer heap
(``loop.call_at``) at their delivery time; a packet due now with nothing ahead of it is
forwarded at once, so an unimpaired shim adds only a read, a model draw and a write.

Streams and datagrams:

- TCP forwards byte chunks as read (up to ``chunk_bytes``). Order is preserved: a chunk is never
  delivered before the one ahead of it (delivery time = max(sampled, previous)). TCP is
  reliable, so a chunk the model loses or the queue drops is delivered one retransmission
  timeout (``tcp_rto_ms``) late instead, counted as ``retransmitted``.
- UDP forwards datagrams; lost or dropped ones are gone, and delays can reorder them (the
  receiving application applies the newest-wins rule if it wants it).

A peer that vanishes (reset, refused, unreachable) ends that flow only: it is logged and every
other flow continues. UDP flows idle for ``udp_idle_s`` are forgotten. Writes do not apply
back-pressure; the shim is meant for control-rate traffic, not bulk transfer.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from trainer.library.net.channel import Transmitter
from trainer.library.net.models import EdgeModel, LinkModel

log = logging.getLogger(__name__)

Address = tuple[str, int]


@dataclass
class DirectionStats:
    """Counters for one direction, summed over flows."""

    packets: int = 0
    bytes: int = 0
    delivered: int = 0
    lost: int = 0
    retransmitted: int = 0


class _Direction:
    """One direction of one flow: packet fate, ordering and delivery on the event loop."""

    def __init__(self, link: LinkModel, seed: np.random.SeedSequence, stats: DirectionStats,
                 ordered: bool, rto_ms: float) -> None:
        self._loop = asyncio.get_running_loop()
        self._tx = Transmitter(link, seed)
        self._stats = stats
        self._ordered = ordered
        self._rto_ms = rto_ms
        self._last_ms = 0.0
        self._pending = 0

    def forward(self, data: bytes, send: Callable[[bytes], Any]) -> None:
        """Deliver ``data`` through ``send`` when the model says it arrives (or never)."""
        now = self._loop.time() * 1000.0
        st = self._stats
        st.packets += 1
        st.bytes += len(data)
        t = self._tx.send(now, 8 * len(data))
        if t is None:
            if not self._ordered:
                st.lost += 1
                return
            st.retransmitted += 1
            t = now + self._rto_ms
        if self._ordered:
            t = max(t, self._last_ms)
            self._last_ms = t
        if t <= now and self._pending == 0:
            st.delivered += 1
            send(data)
            return
        self._pending += 1
        self._loop.call_at(t / 1000.0, self._deliver, send, data)

    def _deliver(self, send: Callable[[bytes], Any], data: bytes) -> None:
        self._pending -= 1
        self._stats.delivered += 1
        try:
            send(data)
        except (OSError, RuntimeError) as exc:  # the peer went away meanwhile
            log.info("delivery dropped: %s", exc)

    def after_pending(self, fn: Callable[[], Any]) -> None:
        """Run ``fn`` once everything already scheduled in this direction is delivered."""
        t = max(self._last_ms, self._loop.time() * 1000.0)
        self._loop.call_at(t / 1000.0, fn)


class WallClockShim:
    """Forward TCP or UDP between clients and ``target`` through an ``EdgeModel``, in real time.

    Use as ``async with WallClockShim(target, edge) as shim:`` and connect to ``shim.address``.
    """

    def __init__(
        self,
        target: Address,
        edge: EdgeModel,
        *,
        protocol: Literal["tcp", "udp"] = "tcp",
        listen: Address = ("127.0.0.1", 0),
        seed: int | None = None,
        tcp_rto_ms: float = 200.0,
        chunk_bytes: int = 65536,
        udp_idle_s: float = 30.0,
    ) -> None:
        if protocol not in ("tcp", "udp"):
            raise ValueError(f"protocol={protocol!r} is not one of tcp, udp")
        if not isinstance(edge, EdgeModel):
            raise ValueError(f"edge={edge!r} is not an EdgeModel")
        self.target = target
        self.edge = edge
        self.protocol = protocol
        self._listen = listen
        self._seeds = np.random.SeedSequence(seed)
        self._rto_ms = float(tcp_rto_ms)
        self._chunk = int(chunk_bytes)
        self._udp_idle_s = float(udp_idle_s)
        self.uplink = DirectionStats()
        self.downlink = DirectionStats()
        self.flows_opened = 0
        self.flows_failed = 0
        self._ids = itertools.count()
        self._server: asyncio.AbstractServer | None = None
        self._front: asyncio.DatagramTransport | None = None
        self._udp_flows: dict[Address, _UdpFlow] = {}
        self._tasks: set[asyncio.Task] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self.address: Address | None = None

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> Address:
        """Start listening; returns the bound address."""
        loop = asyncio.get_running_loop()
        if self.protocol == "tcp":
            self._server = await asyncio.start_server(self._tcp_flow, *self._listen)
            self.address = self._server.sockets[0].getsockname()[:2]
        else:
            self._front, _ = await loop.create_datagram_endpoint(
                lambda: _UdpFront(self), local_addr=self._listen
            )
            self.address = self._front.get_extra_info("sockname")[:2]
            self._spawn(self._udp_sweep())
        return self.address

    async def close(self) -> None:
        """Stop listening and end every flow."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        writers, self._writers = list(self._writers), set()
        for w in writers:
            w.close()
        await asyncio.gather(*(w.wait_closed() for w in writers), return_exceptions=True)
        for flow in list(self._udp_flows.values()):
            flow.close()
        if self._front is not None:
            self._front.close()

    async def __aenter__(self) -> WallClockShim:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def stats(self) -> dict[str, Any]:
        """Counters so far: per direction, and flows opened/failed."""
        return {"uplink": asdict(self.uplink), "downlink": asdict(self.downlink),
                "flows_opened": self.flows_opened, "flows_failed": self.flows_failed}

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _directions(self, ordered: bool) -> tuple[_Direction, _Direction]:
        up_seed, down_seed = self._seeds.spawn(2)
        return (
            _Direction(self.edge.uplink, up_seed, self.uplink, ordered, self._rto_ms),
            _Direction(self.edge.downlink, down_seed, self.downlink, ordered, self._rto_ms),
        )

    # ------------------------------------------------------------------------ TCP

    async def _tcp_flow(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        try:
            await self._tcp_forward(reader, writer)
        except asyncio.CancelledError:
            # close() cancels flows; finishing normally keeps asyncio's stream server from
            # reporting the cancelled handler as an error.
            pass
        finally:
            self._tasks.discard(task)

    async def _tcp_forward(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        flow = next(self._ids)
        peer = writer.get_extra_info("peername")
        self._writers.add(writer)
        try:
            t_reader, t_writer = await asyncio.open_connection(*self.target)
        except OSError as exc:
            self.flows_failed += 1
            log.warning("flow %d from %s: target %s unreachable: %s", flow, peer, self.target, exc)
            self._close_writer(writer)
            return
        self._writers.add(t_writer)
        self.flows_opened += 1
        up, down = self._directions(ordered=True)
        pumps = [asyncio.ensure_future(self._pump(reader, t_writer, up)),
                 asyncio.ensure_future(self._pump(t_reader, writer, down))]
        try:
            done, _ = await asyncio.wait(pumps, return_when=asyncio.FIRST_EXCEPTION)
            for t in done:
                if t.exception() is not None:
                    log.warning("flow %d from %s: peer vanished: %s", flow, peer, t.exception())
                    break
        finally:
            for t in pumps:
                t.cancel()
            await asyncio.gather(*pumps, return_exceptions=True)
            up.after_pending(lambda: self._close_writer(t_writer))
            down.after_pending(lambda: self._close_writer(writer))

    def _close_writer(self, writer: asyncio.StreamWriter) -> None:
        self._writers.discard(writer)
        writer.close()

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    direction: _Direction) -> None:
        write = writer.write
        while True:
            data = await reader.read(self._chunk)
            if not data:
                direction.after_pending(lambda: _half_close(writer))
                return
            if writer.is_closing():
                raise ConnectionResetError("the other side of the flow closed")
            direction.forward(data, write)

    # ------------------------------------------------------------------------ UDP

    def _udp_from_client(self, data: bytes, addr: Address) -> None:
        flow = self._udp_flows.get(addr)
        if flow is None:
            flow = _UdpFlow(self, addr, next(self._ids))
            self._udp_flows[addr] = flow
            self.flows_opened += 1
            self._spawn(flow.open())
        flow.uplink(data)

    def _udp_to_client(self, data: bytes, addr: Address) -> None:
        if self._front is not None and not self._front.is_closing():
            self._front.sendto(data, addr)

    def _udp_drop(self, flow: _UdpFlow, why: str) -> None:
        if self._udp_flows.get(flow.client) is flow:
            del self._udp_flows[flow.client]
            log.warning("udp flow %d from %s dropped: %s", flow.id, flow.client, why)
        flow.close()

    async def _udp_sweep(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self._udp_idle_s / 2)
            cutoff = loop.time() - self._udp_idle_s
            for flow in [f for f in self._udp_flows.values() if f.last_seen < cutoff]:
                self._udp_drop(flow, "idle")


def _half_close(writer: asyncio.StreamWriter) -> None:
    if not writer.is_closing() and writer.can_write_eof():
        writer.write_eof()


class _UdpFront(asyncio.DatagramProtocol):
    def __init__(self, shim: WallClockShim) -> None:
        self._shim = shim

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._shim._udp_from_client(data, addr[:2])


class _UdpFlow(asyncio.DatagramProtocol):
    """One client address's flow to the target, with its own upstream socket."""

    def __init__(self, shim: WallClockShim, client: Address, flow_id: int) -> None:
        self._shim = shim
        self.client = client
        self.id = flow_id
        self._up, self._down = shim._directions(ordered=False)
        self._transport: asyncio.DatagramTransport | None = None
        self._backlog: list[bytes] = []  # datagrams due before the upstream socket is open
        self._closed = False
        self.last_seen = asyncio.get_running_loop().time()

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: self, remote_addr=self._shim.target
            )
        except OSError as exc:
            self._shim.flows_failed += 1
            self._shim._udp_drop(self, f"target unreachable: {exc}")
            return
        if self._closed:
            transport.close()
            return
        self._transport = transport
        for data in self._backlog:
            transport.sendto(data)
        self._backlog.clear()

    def uplink(self, data: bytes) -> None:
        self.last_seen = asyncio.get_running_loop().time()
        self._up.forward(data, self._send_up)

    def _send_up(self, data: bytes) -> None:
        if self._closed:
            return
        if self._transport is None:
            self._backlog.append(data)
        else:
            self._transport.sendto(data)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.last_seen = asyncio.get_running_loop().time()
        self._down.forward(data, lambda d: self._shim._udp_to_client(d, self.client))

    def error_received(self, exc: Exception) -> None:
        self._shim._udp_drop(self, f"peer vanished: {exc}")

    def close(self) -> None:
        self._closed = True
        if self._transport is not None:
            self._transport.close()
