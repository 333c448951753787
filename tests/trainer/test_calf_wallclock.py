"""Wall-clock forwarder on loopback: delays, loss, order, and flows that fail alone."""

from __future__ import annotations

import asyncio
import time

from trainer.library.net import BernoulliLoss, ConstantDelay, EdgeModel, LinkModel
from trainer.library.net.wallclock import WallClockShim


class EchoServer:
    """A TCP echo server that closes its connections on ``close``; b"die" aborts one."""

    def __init__(self, server: asyncio.AbstractServer, writers: set) -> None:
        self._server, self._writers = server, writers

    async def close(self) -> None:
        self._server.close()
        for w in list(self._writers):
            w.close()
        await asyncio.gather(*(w.wait_closed() for w in self._writers), return_exceptions=True)
        await self._server.wait_closed()


async def tcp_echo_server() -> tuple[EchoServer, tuple[str, int]]:
    writers: set[asyncio.StreamWriter] = set()

    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.add(writer)
        while data := await reader.read(65536):
            if data == b"die":
                writer.transport.abort()
                return
            writer.write(data)
        writer.close()
        await writer.wait_closed()

    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    return EchoServer(server, writers), server.sockets[0].getsockname()[:2]


class UdpEcho(asyncio.DatagramProtocol):
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.transport.sendto(data, addr)


class UdpClient(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr) -> None:
        self.got.put_nowait(data)


def edge(delay_ms: float = 0.0, loss: float = 0.0) -> EdgeModel:
    return EdgeModel.symmetric(LinkModel(ConstantDelay(delay_ms), BernoulliLoss(loss)))


def test_tcp_delay_and_order() -> None:
    async def main() -> None:
        server, target = await tcp_echo_server()
        async with WallClockShim(target, edge(30.0), seed=0) as shim:
            r, w = await asyncio.open_connection(*shim.address)
            t0 = time.perf_counter()
            w.write(b"ping")
            assert await r.readexactly(4) == b"ping"
            rtt = time.perf_counter() - t0
            assert 0.058 <= rtt < 0.5  # 30 ms each way
            msgs = [f"{i:04d}".encode() for i in range(50)]
            for m in msgs:
                w.write(m)
            assert await r.readexactly(200) == b"".join(msgs)
            w.close()
            await w.wait_closed()
            assert shim.stats()["uplink"]["bytes"] == 204
        await server.close()

    asyncio.run(main())


def test_tcp_loss_becomes_retransmission_delay() -> None:
    async def main() -> None:
        server, target = await tcp_echo_server()
        lossy = EdgeModel(uplink=LinkModel(loss=BernoulliLoss(1.0)), downlink=LinkModel())
        async with WallClockShim(target, lossy, tcp_rto_ms=50.0) as shim:
            r, w = await asyncio.open_connection(*shim.address)
            t0 = time.perf_counter()
            w.write(b"x")
            assert await r.readexactly(1) == b"x"
            assert time.perf_counter() - t0 >= 0.048
            assert shim.stats()["uplink"]["retransmitted"] == 1
            w.close()
            await w.wait_closed()
        await server.close()

    asyncio.run(main())


def test_tcp_vanished_peer_drops_only_its_flow() -> None:
    async def main() -> None:
        server, target = await tcp_echo_server()
        async with WallClockShim(target, edge()) as shim:
            r1, w1 = await asyncio.open_connection(*shim.address)
            r2, w2 = await asyncio.open_connection(*shim.address)
            w1.write(b"die")
            assert await asyncio.wait_for(r1.read(), 2.0) == b""  # flow 1 ends
            w2.write(b"still here")
            assert await asyncio.wait_for(r2.readexactly(10), 2.0) == b"still here"
            for w in (w1, w2):
                w.close()
                await w.wait_closed()
        await server.close()

    asyncio.run(main())


def test_tcp_unreachable_target_is_counted() -> None:
    async def main() -> None:
        server, target = await tcp_echo_server()
        await server.close()
        async with WallClockShim(target, edge()) as shim:
            r, w = await asyncio.open_connection(*shim.address)
            assert await asyncio.wait_for(r.read(), 2.0) == b""
            assert shim.flows_failed == 1
            w.close()
            await w.wait_closed()

    asyncio.run(main())


def test_udp_forwarding_and_loss() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        echo, _ = await loop.create_datagram_endpoint(UdpEcho, local_addr=("127.0.0.1", 0))
        target = echo.get_extra_info("sockname")[:2]
        async with WallClockShim(target, edge(10.0), protocol="udp", seed=1) as shim:
            cli, proto = await loop.create_datagram_endpoint(UdpClient, remote_addr=shim.address)
            cli.sendto(b"hello")
            assert await asyncio.wait_for(proto.got.get(), 2.0) == b"hello"
            cli.close()
            assert shim.stats()["downlink"]["delivered"] == 1
        async with WallClockShim(target, edge(loss=1.0), protocol="udp") as shim:
            cli, proto = await loop.create_datagram_endpoint(UdpClient, remote_addr=shim.address)
            for _ in range(5):
                cli.sendto(b"gone")
            await asyncio.sleep(0.05)
            assert proto.got.empty() and shim.stats()["uplink"]["lost"] == 5
            cli.close()
        echo.close()

    asyncio.run(main())
