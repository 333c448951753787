"""Shared helpers for the bridge tests: keys, sample packets, raw-socket peers."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Coroutine
from typing import Any

import numpy as np

from bridge import (
    PROTOCOL_VERSION,
    Data,
    FeatureMap,
    Hello,
    HelloStage,
    KeyStore,
    Packet,
    StreamDecoder,
    auth_response,
    encode,
)

DEVICE = "pi-01"
KEY = bytes(range(32))
KEYS = KeyStore({DEVICE: KEY, "pi-02": bytes(range(32, 64))})


def run(coroutine: Coroutine[Any, Any, Any], timeout: float = 10.0) -> Any:
    """Run one test coroutine on a fresh event loop, failing it if it hangs."""
    return asyncio.run(asyncio.wait_for(coroutine, timeout))


def feature_map(seed: int = 0, shape: tuple[int, int, int] = (4, 8, 8)) -> FeatureMap:
    rng = np.random.default_rng(seed)
    return FeatureMap(rng.integers(0, 256, shape, dtype=np.uint8), 0.05)


def checksum(session: object, data: Data) -> int:
    """Action handler: the sum of the observation's bytes, so answers are checkable."""
    return int(data.body.data.sum())


class RawPeer:
    """A blocking-socket peer that speaks the protocol by hand (or not at all)."""

    def __init__(self, address: Any, family: int = socket.AF_INET, timeout: float = 3.0):
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(address)
        self.decoder = StreamDecoder()
        self.queued: list[Packet] = []

    def send(self, data: bytes | bytearray) -> None:
        self.sock.sendall(data)

    def recv_packet(self) -> Packet:
        while not self.queued:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("peer closed")
            self.queued.extend(self.decoder.feed(chunk))
        return self.queued.pop(0)

    def read_until_closed(self) -> tuple[list[Packet], bool]:
        """Every packet the server still sends, and whether it closed cleanly (EOF)."""
        packets, self.queued = self.queued, []
        while True:
            try:
                chunk = self.sock.recv(65536)
            except ConnectionResetError:
                return packets, False
            if not chunk:
                return packets, True
            packets.extend(self.decoder.feed(chunk))

    def handshake(self, device_id: str = DEVICE, key: bytes = KEY) -> bytes:
        """Authenticate; returns the RESPONSE packet's bytes as sent."""
        self.send(encode(Hello(HelloStage.CLIENT_HELLO, device_id)))
        challenge = self.recv_packet()
        assert isinstance(challenge, Hello) and challenge.stage == HelloStage.CHALLENGE
        token = auth_response(key, challenge.token, device_id, PROTOCOL_VERSION)
        response = bytes(encode(Hello(HelloStage.RESPONSE, device_id, token)))
        self.send(response)
        accept = self.recv_packet()
        assert isinstance(accept, Hello) and accept.stage == HelloStage.ACCEPT
        return response

    def close(self) -> None:
        self.sock.close()
