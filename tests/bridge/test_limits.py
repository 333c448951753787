"""Limits on unauthenticated peers (issue 27, finding 5 and the challenge table of 6).

Real sockets on loopback only; every flood is bounded in count and time. Sources other
than 127.0.0.1 are other loopback addresses (127.0.0.2 ... all route to lo on Linux).

- idle unauthenticated sockets beyond the per-address cap, and beyond the global cap from
  many addresses, under a low descriptor limit: a legitimate device is still served, and
  the server says why it refused or dropped the others, in one rate-limited line;
- mass handshakes from one source leave another source's pending challenge alone;
- over UDP no unauthenticated datagram gets an answer larger than itself, nothing is sent
  unprompted before ACCEPT, and the padded CLIENT_HELLO is the one docs/protocol.md gives.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bridge import (
    Authenticator,
    Data,
    ErrorCode,
    Hello,
    HelloStage,
    ServerOptions,
    Vector,
    auth_response,
    connect_tcp,
    connect_udp,
    decode_datagram,
    encode,
    serve_tcp,
    serve_udp,
)
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, run

ROOT = Path(__file__).resolve().parents[2]
NOFILE = 128
"""The server process's descriptor limit in the flood tests: a flood of a little more than
this stopped the old server accepting, and the default cap becomes 128 / 4 = 32."""

# A server in a process of its own, with a low RLIMIT_NOFILE and the default limits.
SERVER = textwrap.dedent("""
    import asyncio, logging, resource, sys
    resource.setrlimit(resource.RLIMIT_NOFILE, ({nofile}, {nofile}))
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(message)s")
    from bridge import serve_tcp
    from tests.bridge.bridge_support import KEYS

    async def main():
        server = await serve_tcp("127.0.0.1", 0, lambda s, d: d.body.data, keys=KEYS)
        print(server.port, flush=True)
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        loop.add_reader(sys.stdin.fileno(), lambda: done.done() or done.set_result(None))
        await done
        server.close()

    asyncio.run(main())
""")


@contextlib.contextmanager
def server_process(nofile: int = NOFILE):
    """A TCP bridge server in a child process; yields (port, a function giving its stderr)."""
    proc = subprocess.Popen([sys.executable, "-c", SERVER.format(nofile=nofile)], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip().isdigit(), proc.stderr.read()
        err: list[str] = []
        yield int(line), lambda: err[0] if err else ""
    finally:
        try:  # closes the child's stdin: it stops
            _, stderr = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, stderr = proc.communicate()
        err.append(stderr)


def idle_sockets(port: int, sources: list[str], per_source: int) -> list[socket.socket]:
    """``per_source`` idle TCP connections from each source address (never a byte sent)."""
    sockets = []
    for source in sources:
        for _ in range(per_source):
            sock = socket.socket()
            sock.settimeout(2.0)
            sock.bind((source, 0))
            try:
                sock.connect(("127.0.0.1", port))
            except OSError:
                sock.close()
                continue
            sockets.append(sock)
    return sockets


def closed_by_server(sockets: list[socket.socket]) -> int:
    """How many of ``sockets`` the server has closed (EOF or reset) within a moment."""
    closed = 0
    for sock in sockets:
        sock.settimeout(0.05)
        try:
            if sock.recv(1) == b"":
                closed += 1
        except (TimeoutError, BlockingIOError):
            pass
        except OSError:
            closed += 1
    return closed


async def served(port: int) -> list[float]:
    """A legitimate device (from 127.0.0.1) authenticates and gets an answer."""
    conn = await connect_tcp("127.0.0.1", port, device_id=DEVICE, key=KEY, timeout=3.0)
    async with conn:
        action = await conn.request(Data(0, 1, Vector([1.5, -2.0])), timeout=3.0)
    return list(action.value)


def test_idle_sockets_beyond_the_per_address_cap_are_refused_and_a_device_is_served():
    with server_process() as (port, stderr):
        # More idle sockets from one address than the server has descriptors.
        flood = idle_sockets(port, ["127.0.0.2"], NOFILE + 30)
        try:
            start = time.monotonic()
            assert run(served(port), timeout=8) == [1.5, -2.0]
            assert time.monotonic() - start < 3
            # All but the 16 the address may hold were closed at once.
            assert closed_by_server(flood) >= len(flood) - 16
        finally:
            for sock in flood:
                sock.close()
    log = stderr()
    refusals = [line for line in log.splitlines() if "refusing a connection" in line]
    assert len(refusals) == 1, log  # rate-limited: one line for the whole flood
    assert "from 127.0.0.2: it already holds 16 unauthenticated sessions " \
           "(max_unauthenticated_per_address 16)" in refusals[0]


def test_idle_sockets_beyond_the_global_cap_are_dropped_and_a_device_is_served():
    sources = [f"127.0.0.{i}" for i in range(2, 12)]  # 10 addresses, under 16 each
    with server_process() as (port, stderr):
        flood = idle_sockets(port, sources, 14)  # 140: more than the 128 descriptors
        try:
            assert run(served(port), timeout=8) == [1.5, -2.0]
            # At most the global default (128 / 4) were ever kept waiting.
            assert closed_by_server(flood) >= len(flood) - 32
        finally:
            for sock in flood:
                sock.close()
    log = stderr()
    drops = [line for line in log.splitlines() if "dropping the oldest" in line]
    assert len(drops) == 1, log
    assert "32 unauthenticated sessions (max_unauthenticated 32)" in drops[0]
    assert "refusing" not in log  # no address reached its own cap


def test_authenticated_sessions_do_not_count_against_the_caps():
    options = ServerOptions(max_unauthenticated=2, max_unauthenticated_per_address=1)

    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, lambda s, d: d.body.data, keys=KEYS,
                                   options=options) as server:
            conns = [await connect_tcp("127.0.0.1", server.port, device_id=DEVICE, key=KEY)
                     for _ in range(5)]
            answers = [list((await c.request(Data(0, i, Vector([i])), timeout=2)).value)
                       for i, c in enumerate(conns)]
            waiting = server.limiter.unauthenticated
            for conn in conns:
                await conn.close()
            return answers, waiting

    answers, waiting = run(scenario())
    assert answers == [[float(i)] for i in range(5)] and waiting == 0


def test_the_default_global_cap_leaves_most_descriptors_to_the_rest():
    import resource

    from bridge.limits import default_max_unauthenticated

    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    default = ServerOptions().unauthenticated_limit
    assert default == default_max_unauthenticated() <= 256
    if soft != resource.RLIM_INFINITY:
        assert default <= soft // 4


# --- the pending-challenge table ------------------------------------------------------


def test_mass_challenges_from_one_source_do_not_evict_another_sources():
    auth = Authenticator(KEYS)
    nonce = auth.challenge(DEVICE, 1, source="127.0.0.1")
    for _ in range(5000):
        auth.challenge("pi-02", 1, source="127.0.0.2")
    assert auth.pending_from("127.0.0.2") <= 16 and auth.pending <= 17
    assert auth.verify(nonce, DEVICE, 1, auth_response(KEY, nonce, DEVICE, 1))


def test_a_full_table_drops_the_busiest_sources_challenge():
    auth = Authenticator(KEYS, max_pending=8, max_pending_per_source=4)
    mine = auth.challenge(DEVICE, 1, source="a")
    for i in range(40):
        auth.challenge("pi-02", 1, source=f"flood-{i % 3}")
    assert auth.pending == 8
    assert auth.verify(mine, DEVICE, 1, auth_response(KEY, mine, DEVICE, 1))


def padded_hello(device_id: str) -> bytes:
    """CLIENT_HELLO padded as docs/protocol.md says for UDP: a 32-byte zero token."""
    return bytes(encode(Hello(HelloStage.CLIENT_HELLO, device_id, bytes(32))))


def test_a_udp_flood_of_handshakes_from_one_source_keeps_anothers_challenge():
    flood_size = 6000  # beyond the old table's 4096 entries

    async def scenario():
        async with await serve_udp("127.0.0.1", 0, lambda s, d: d.body.data,
                                   keys=KEYS) as server:
            port = server.port

            def handshake_around_a_flood():
                me = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                me.settimeout(2.0)
                me.sendto(padded_hello(DEVICE), ("127.0.0.1", port))
                challenge = decode_datagram(me.recv(65536))
                assert challenge.stage == HelloStage.CHALLENGE
                hello = padded_hello("pi-02")
                sent = 0
                while sent < flood_size:  # paced, so the kernel's buffer drops none
                    batch = []
                    for _ in range(100):
                        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                        sock.bind(("127.0.0.2", 0))
                        sock.sendto(hello, ("127.0.0.1", port))
                        batch.append(sock)
                    sent += len(batch)
                    time.sleep(0.01)
                    for sock in batch:
                        sock.close()
                time.sleep(0.3)
                mac = auth_response(KEY, challenge.token, DEVICE, 1)
                me.sendto(bytes(encode(Hello(HelloStage.RESPONSE, DEVICE, mac))),
                          ("127.0.0.1", port))
                reply = decode_datagram(me.recv(65536))
                me.close()
                return reply

            return await asyncio.to_thread(handshake_around_a_flood)

    reply = run(scenario(), timeout=30)
    assert type(reply) is Hello and reply.stage == HelloStage.ACCEPT, reply


# --- UDP: no amplification ----------------------------------------------------------------


class UdpProbe:
    """A raw UDP peer that counts every byte it sends and receives."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port = port
        self.sent = 0
        self.received = 0
        self.largest_ratio = 0.0

    def exchange(self, datagram: bytes, wait: float = 0.5) -> list[bytes]:
        self.sock.sendto(datagram, ("127.0.0.1", self.port))
        self.sent += len(datagram)
        replies = self.drain(wait)
        for reply in replies:
            self.largest_ratio = max(self.largest_ratio, len(reply) / len(datagram))
        return replies

    def drain(self, wait: float) -> list[bytes]:
        replies = []
        self.sock.settimeout(wait)
        while True:
            try:
                reply = self.sock.recv(65536)
            except TimeoutError:
                return replies
            self.received += len(reply)
            replies.append(reply)
            self.sock.settimeout(0.05)


def test_no_unauthenticated_udp_datagram_gets_a_larger_answer():
    options = ServerOptions(max_payload=65502, idle_timeout=60.0, handshake_timeout=0.4)

    async def scenario():
        async with await serve_udp("127.0.0.1", 0, lambda s, d: d.body.data, keys=KEYS,
                                   options=options) as server:
            def probe():
                p = UdpProbe(server.port)
                long_id = "d" * 255
                results = {
                    "unpadded": p.exchange(bytes(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))),
                    "unpadded_long": p.exchange(bytes(encode(
                        Hello(HelloStage.CLIENT_HELLO, long_id)))),
                    "bad_version": p.exchange(bytes(encode(
                        Hello(HelloStage.CLIENT_HELLO, DEVICE, bytes(32), version=9)))),
                    "header_only": p.exchange(b"\x01\xff\xff\xff\xff"),
                    "tiny": p.exchange(b"\x04"),
                    "data_first": p.exchange(bytes(encode(Data(0, 0, Vector([1.0]))))),
                    "padded": p.exchange(padded_hello(DEVICE)),
                }
                # The handshake then times out: no unprompted ERROR(TIMEOUT) comes.
                results["later"] = p.drain(1.0)
                results["wrong_mac"] = [p.exchange(padded_hello(DEVICE))[0], *p.exchange(
                    bytes(encode(Hello(HelloStage.RESPONSE, DEVICE, bytes(32)))))]
                p.sock.close()
                return p, results

            return await asyncio.to_thread(probe)

    probe, results = run(scenario(), timeout=20)
    assert probe.largest_ratio <= 1.0, probe.largest_ratio
    assert probe.received <= probe.sent
    (unpadded,) = results["unpadded"]
    error = decode_datagram(unpadded)
    assert error.code == ErrorCode.MALFORMED and "padding".startswith(error.message[:7])
    long_error = decode_datagram(results["unpadded_long"][0])
    assert long_error.message.startswith("padding: a CLIENT_HELLO over UDP must be at least "
                                         "297 bytes")
    assert decode_datagram(results["bad_version"][0]).code == ErrorCode.UNSUPPORTED_VERSION
    assert results["header_only"] == [] and results["tiny"] == []
    assert decode_datagram(results["data_first"][0]).code == ErrorCode.UNEXPECTED_PACKET
    (challenge,) = results["padded"]
    assert decode_datagram(challenge).stage == HelloStage.CHALLENGE
    assert len(challenge) == len(padded_hello(DEVICE))
    assert results["later"] == []
    assert decode_datagram(results["wrong_mac"][1]).code == ErrorCode.AUTH_FAILED


def test_connect_udp_pads_its_hello_and_is_served():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, lambda s, d: d.body.data,
                                   keys=KEYS) as server:
            conn = await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=KEY)
            async with conn:
                action = await conn.request(Data(0, 1, Vector([4.0])), timeout=2.0)
            return list(action.value)

    assert run(scenario()) == [4.0]


def test_the_padded_client_hello_is_the_one_the_protocol_document_gives():
    doc = " ".join((ROOT / "docs" / "protocol.md").read_text().split())
    spaced = "01 0000002a 0001 01 05 70692d3031 20"
    assert spaced in doc
    wire = padded_hello("pi-01")
    assert wire.hex() == spaced.replace(" ", "") + "00" * 32
    assert len(wire) == len(encode(Hello(HelloStage.CHALLENGE, "pi-01", bytes(32))))


def test_udp_sessions_are_capped_per_address_like_streams():
    options = ServerOptions(max_payload=65502, idle_timeout=60.0,
                            max_unauthenticated_per_address=3)

    async def scenario():
        async with await serve_udp("127.0.0.1", 0, lambda s, d: d.body.data, keys=KEYS,
                                   options=options) as server:
            def flood():
                answered = 0
                for _ in range(10):
                    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    sock.bind(("127.0.0.2", 0))
                    sock.settimeout(0.3)
                    sock.sendto(padded_hello("pi-02"), ("127.0.0.1", server.port))
                    with contextlib.suppress(TimeoutError):
                        sock.recv(65536)
                        answered += 1
                    sock.close()
                return answered

            answered = await asyncio.to_thread(flood)
            conn = await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=KEY)
            async with conn:
                action = await conn.request(Data(0, 1, Vector([2.0])), timeout=2.0)
            return answered, list(action.value), server.limiter.refused

    answered, value, refused = run(scenario())
    assert answered == 3 and refused == 7 and value == [2.0]


@pytest.mark.skipif(not hasattr(socket, "SO_PEERCRED"), reason="needs SO_PEERCRED")
def test_unix_socket_peers_are_counted_by_uid(tmp_path):
    from bridge import serve_unix

    options = ServerOptions(max_unauthenticated_per_address=2)

    async def scenario():
        path = tmp_path / "b.sock"
        async with await serve_unix(path, lambda s, d: d.body.data, keys=KEYS,
                                    options=options) as server:
            idle = [socket.socket(socket.AF_UNIX) for _ in range(2)]
            for sock in idle:
                sock.connect(str(path))
            await asyncio.sleep(0.1)
            counted = server.limiter.count(f"uid {os.getuid()}")
            for sock in idle:
                sock.close()
            return counted

    assert run(scenario()) == 2


def test_limit_options_are_checked():
    with pytest.raises(ValueError, match="max_unauthenticated 0 is less than 1"):
        ServerOptions(max_unauthenticated=0)
    with pytest.raises(ValueError, match="max_unauthenticated_per_address 0"):
        ServerOptions(max_unauthenticated_per_address=0)

