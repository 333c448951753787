"""UDP endpoint: handshake and round trip over datagrams, and a misbehaving address."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from bridge import (
    Data,
    ErrorCode,
    Hello,
    HelloStage,
    RemoteError,
    connect_udp,
    decode_datagram,
    encode,
    serve_udp,
)
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, checksum, feature_map, run


def test_udp_round_trip_with_authentication():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, checksum, keys=KEYS) as server:
            async with await connect_udp(
                "127.0.0.1", server.port, device_id=DEVICE, key=KEY
            ) as client:
                for seq in range(5):
                    body = feature_map(seq)
                    action = await client.request(Data(2, seq, body), timeout=2.0)
                    assert (action.seq, action.value) == (seq, int(body.data.sum()))
                assert [s.device_id for s in server.sessions] == [DEVICE]

    run(scenario())


def test_udp_wrong_key_is_rejected():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, checksum, keys=KEYS) as server:
            with pytest.raises(RemoteError) as info:
                await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=b"w" * 32)
            assert info.value.code == ErrorCode.AUTH_FAILED

    run(scenario())


def test_garbled_datagrams_get_error_while_other_address_continues():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, checksum, keys=KEYS) as server:
            client = await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=KEY)

            def attack():
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.settimeout(2.0)
                replies = []
                for garbage in (
                    b"\x02\x00",
                    b"\x09\x00\x00\x00\x00",
                    bytes(encode(Data(0, 0, feature_map()))),
                ):
                    sock.sendto(garbage, ("127.0.0.1", server.port))
                    # Never more bytes than received: datagrams shorter than an ERROR (7 bytes)
                    # get no answer at all.
                    sock.settimeout(0.3 if len(garbage) < 7 else 2.0)
                    try:
                        reply = sock.recv(65536)
                    except TimeoutError:
                        replies.append(None)
                        continue
                    assert len(reply) <= len(garbage)
                    replies.append(decode_datagram(reply))
                sock.close()
                return replies

            async with client:
                replies = await asyncio.to_thread(attack)
                assert [r and r.code for r in replies] == [
                    None,
                    None,
                    ErrorCode.UNEXPECTED_PACKET,
                ]
                action = await client.request(Data(0, 1, feature_map(1)), timeout=2.0)
                assert action.value == int(feature_map(1).data.sum())
                assert len(server.sessions) == 1

    run(scenario())


def test_repeated_client_hello_restarts_the_handshake():
    async def scenario():
        async with await serve_udp(
            "127.0.0.1", 0, lambda s, d: np.float32(0.5), keys=None
        ) as server:

            def hello_twice():
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.settimeout(2.0)
                hello = bytes(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))
                replies = []
                for _ in range(2):
                    sock.sendto(hello, ("127.0.0.1", server.port))
                    replies.append(decode_datagram(sock.recv(65536)))
                sock.sendto(bytes(encode(Data(0, 0, feature_map()))), ("127.0.0.1", server.port))
                replies.append(decode_datagram(sock.recv(65536)))
                sock.close()
                return replies

            first, second, action = await asyncio.to_thread(hello_twice)
            assert first.stage == second.stage == HelloStage.ACCEPT
            assert action.value.tolist() == [0.5]

    run(scenario())
