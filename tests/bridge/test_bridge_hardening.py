"""Limits on unauthenticated and stalled peers, and handshake errors by the documented code."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

import bridge.server
from bridge import (
    PROTOCOL_VERSION,
    Data,
    ErrorCode,
    Heartbeat,
    Hello,
    HelloStage,
    ServerOptions,
    StreamDecoder,
    auth_response,
    connect_tcp,
    connect_udp,
    decode_datagram,
    encode,
    serve_tcp,
    serve_udp,
)
from bridge import Error as ErrorPacket
from bridge.packets import HELLO_MAX_PAYLOAD
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, RawPeer, checksum, feature_map, run

HUGE = 16 * 1024 * 1024


def header(ptype: int, length: int) -> bytes:
    return bytes([ptype]) + length.to_bytes(4, "big")


class RecordingDecoder(StreamDecoder):
    """A real StreamDecoder that remembers every instance the server creates."""

    made: list[StreamDecoder] = []

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        RecordingDecoder.made.append(self)


@pytest.fixture
def decoders(monkeypatch):
    RecordingDecoder.made = []
    monkeypatch.setattr(bridge.server, "StreamDecoder", RecordingDecoder)
    return RecordingDecoder.made


def exchange(port: int, *chunks: bytes, handshake: bool = False, key: bytes = KEY):
    """Send ``chunks`` from a raw peer (after the handshake if asked); read until closed."""
    peer = RawPeer(("127.0.0.1", port))
    try:
        if handshake:
            peer.handshake(key=key)
        for chunk in chunks:
            peer.send(chunk)
        return peer.read_until_closed()
    finally:
        peer.close()


def test_server_options_reject_limits_that_break_the_protocol():
    with pytest.raises(ValueError, match="max_handshake_payload 100 is not in 515..16777216"):
        ServerOptions(max_handshake_payload=100)
    with pytest.raises(ValueError, match="packet_timeout 0 is not a positive number"):
        ServerOptions(packet_timeout=0)
    with pytest.raises(ValueError, match="max_payload 0 is not in 1..16777216"):
        ServerOptions(max_payload=0)


def test_largest_legal_hello_fits_the_handshake_limit():
    hello = Hello(HelloStage.CLIENT_HELLO, "d" * 255, b"t" * 255)
    assert len(encode(hello)) - 5 == HELLO_MAX_PAYLOAD == 515
    assert HELLO_MAX_PAYLOAD <= ServerOptions().max_handshake_payload

    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def send_hello():
                peer = RawPeer(("127.0.0.1", server.port))
                peer.send(encode(hello))
                reply = peer.recv_packet()
                peer.close()
                return reply

            reply = await asyncio.to_thread(send_hello)
            assert reply.stage == HelloStage.CHALLENGE

    run(scenario())


def test_huge_hello_is_refused_from_its_header_without_buffering(decoders):
    async def scenario():
        options = ServerOptions(handshake_timeout=5.0)
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS, options=options) as srv:
            good = await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=KEY)
            async with good:
                # Only the 5-byte header: OVERSIZED (not TIMEOUT) shows no body was awaited.
                replies, clean = await asyncio.to_thread(exchange, srv.port, header(1, HUGE))
                assert clean
                expected = f"payload length {HUGE} exceeds max_handshake_payload 1024"
                assert [(r.code, r.message) for r in replies] == [(ErrorCode.OVERSIZED, expected)]
                # The header plus 1 MiB of its body in one go: nothing of it is kept.
                flood = header(1, HUGE) + bytes(1024 * 1024)
                replies, _ = await asyncio.to_thread(exchange, srv.port, flood)
                assert replies[-1].code == ErrorCode.OVERSIZED
                assert (await good.request(Data(0, 1, feature_map(1)))).seq == 1
            assert len(decoders) == 3
            assert max(d.peak_pending for d in decoders) <= 5 + 1024

    run(scenario())


def test_large_packet_before_accept_is_refused_but_allowed_after():
    big = Data(0, 0, feature_map(2, (12, 21, 21)))
    assert len(encode(big)) > 5000

    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def mid_handshake():
                peer = RawPeer(("127.0.0.1", server.port))
                peer.send(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))
                assert peer.recv_packet().stage == HelloStage.CHALLENGE
                peer.send(encode(big))
                replies = peer.read_until_closed()
                peer.close()
                return replies

            replies, clean = await asyncio.to_thread(mid_handshake)
            assert clean and replies[-1].code == ErrorCode.OVERSIZED
            assert "exceeds max_handshake_payload 1024" in replies[-1].message
            async with await connect_tcp(
                "127.0.0.1", server.port, device_id=DEVICE, key=KEY
            ) as client:
                action = await client.request(big)
                assert action.value == int(big.body.data.sum())

    run(scenario())


def test_udp_applies_the_handshake_limit_until_accept():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def oversized_hello():
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.settimeout(2.0)
                hello = header(1, 2000) + bytes(2000)
                sock.sendto(hello, ("127.0.0.1", server.port))
                reply = decode_datagram(sock.recv(65536))
                sock.close()
                return reply

            reply = await asyncio.to_thread(oversized_hello)
            assert reply.code == ErrorCode.OVERSIZED
            assert "payload length 2000 exceeds max_handshake_payload 1024" in reply.message
            async with await connect_udp(
                "127.0.0.1", server.port, device_id=DEVICE, key=KEY
            ) as client:
                body = feature_map(3, (4, 21, 21))
                action = await client.request(Data(0, 0, body), timeout=2.0)
                assert action.value == int(body.data.sum())

    run(scenario())


def test_stalled_partial_packet_times_out_while_other_clients_continue():
    async def scenario():
        options = ServerOptions(packet_timeout=0.3)
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS, options=options) as srv:
            good = await connect_tcp("127.0.0.1", srv.port, device_id=DEVICE, key=KEY)
            async with good:
                started = time.monotonic()
                partial = header(2, 100) + bytes(10)
                replies, clean = await asyncio.to_thread(
                    exchange, srv.port, partial, handshake=True
                )
                assert clean and len(replies) == 1
                assert replies[0].code == ErrorCode.TIMEOUT
                assert "partial packet (15 bytes) stalled" in replies[0].message
                assert "exceeds packet_timeout 0.3 s" in replies[0].message
                assert time.monotonic() - started >= 0.3
                assert (await good.request(Data(0, 2, feature_map(2)))).seq == 2

    run(scenario())


def test_slow_but_steady_packet_is_not_a_stall():
    wire = bytes(encode(Data(0, 9, feature_map(4))))
    steps = [wire[i : i + len(wire) // 6 + 1] for i in range(0, len(wire), len(wire) // 6 + 1)]

    async def scenario():
        options = ServerOptions(packet_timeout=0.6)
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS, options=options) as srv:

            def trickle():
                peer = RawPeer(("127.0.0.1", srv.port))
                peer.handshake()
                for step in steps:
                    peer.send(step)
                    time.sleep(0.15)
                reply = peer.recv_packet()
                peer.close()
                return reply

            assert len(steps) >= 6  # about a second in all, longer than packet_timeout
            action = await asyncio.to_thread(trickle)
            assert (action.seq, action.value) == (9, int(feature_map(4).data.sum()))

    run(scenario())


def test_response_with_other_version_gets_unsupported_version():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def respond_with_version_2():
                peer = RawPeer(("127.0.0.1", server.port))
                peer.send(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))
                nonce = peer.recv_packet().token
                token = auth_response(KEY, nonce, DEVICE, 2)
                peer.send(encode(Hello(HelloStage.RESPONSE, DEVICE, token, version=2)))
                replies = peer.read_until_closed()
                peer.close()
                return replies

            replies, clean = await asyncio.to_thread(respond_with_version_2)
            assert clean and len(replies) == 1
            assert replies[0].code == ErrorCode.UNSUPPORTED_VERSION
            assert replies[0].message == (
                f"protocol version 2 is not supported (server speaks {PROTOCOL_VERSION})"
            )
            assert server._authenticator.pending == 0  # the unanswered nonce is dropped

    run(scenario())


@pytest.mark.parametrize("after_hello", [False, True], ids=["before-hello", "before-response"])
def test_heartbeat_before_accept_is_refused(after_hello):
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def heartbeat_early():
                peer = RawPeer(("127.0.0.1", server.port))
                if after_hello:
                    peer.send(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))
                    assert peer.recv_packet().stage == HelloStage.CHALLENGE
                peer.send(encode(Heartbeat(5)))
                replies = peer.read_until_closed()
                peer.close()
                return replies

            replies, clean = await asyncio.to_thread(heartbeat_early)
            assert clean and len(replies) == 1 and isinstance(replies[0], ErrorPacket)
            assert replies[0].code == ErrorCode.UNEXPECTED_PACKET
            assert replies[0].message == (
                "HEARTBEAT before authentication: only HELLO is allowed until ACCEPT"
            )

    run(scenario())


def test_heartbeat_before_accept_is_refused_over_udp():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def heartbeat_early():
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.settimeout(2.0)
                sock.sendto(bytes(encode(Heartbeat(5))), ("127.0.0.1", server.port))
                raw = sock.recv(65536)
                sock.close()
                return raw

            raw = await asyncio.to_thread(heartbeat_early)
            # No amplification: the ERROR is cut to the 14 bytes of the HEARTBEAT.
            assert len(raw) <= len(encode(Heartbeat(5)))
            reply = decode_datagram(raw)
            assert reply.code == ErrorCode.UNEXPECTED_PACKET
            assert "HEARTBEAT before authentication".startswith(reply.message)

    run(scenario())
