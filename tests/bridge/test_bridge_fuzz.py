"""Random bytes thrown at a live TCP server: the bad peer is dropped, others carry on."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge import (
    Data,
    Error,
    Hello,
    HelloStage,
    ProtocolError,
    StreamDecoder,
    connect_tcp,
    encode,
    serve_tcp,
)
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, RawPeer, checksum, feature_map


class LiveServer:
    """A server plus a well-behaved client issuing requests nonstop, on a background loop."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.answers = 0
        self.failures: list[BaseException] = []
        self.server = self.call(serve_tcp("127.0.0.1", 0, checksum, keys=KEYS))
        self.client = self.call(
            connect_tcp("127.0.0.1", self.server.port, device_id=DEVICE, key=KEY)
        )
        self.traffic = asyncio.run_coroutine_threadsafe(self._good_traffic(), self.loop)

    def call(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout=10)

    async def _good_traffic(self) -> None:
        seq = 0
        body = feature_map(5)
        expected = int(body.data.sum())
        while True:
            try:
                action = await self.client.request(Data(0, seq, body), timeout=5)
                assert action.value == expected and action.seq == seq
            except Exception as exc:  # recorded and asserted on by the test
                self.failures.append(exc)
                return
            self.answers += 1
            seq += 1
            await asyncio.sleep(0.001)

    async def _session_count(self) -> int:
        return len(self.server.sessions)

    def wait_for_sessions(self, count: int, timeout: float = 2.0) -> int:
        deadline = time.monotonic() + timeout
        while (current := self.call(self._session_count())) != count:
            if time.monotonic() > deadline:
                return current
            time.sleep(0.005)
        return current

    def stop(self) -> None:
        self.traffic.cancel()

        async def shut():
            await self.client.close()
            self.server.close()
            await self.server.wait_closed()

        self.call(shut())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        self.loop.close()


@pytest.fixture(scope="module")
def live():
    server = LiveServer()
    yield server
    server.stop()


def _header(ptype: int, length: int) -> bytes:
    return bytes([ptype]) + length.to_bytes(4, "big")


garbage = st.one_of(
    st.binary(min_size=1, max_size=600),
    st.builds(
        lambda t, n, tail: _header(t, n) + tail,
        st.integers(0, 255),
        st.integers(0, 2**32 - 1),
        st.binary(max_size=300),
    ),
    st.builds(
        lambda t, tail: _header(t, len(tail)) + tail, st.integers(1, 7), st.binary(max_size=300)
    ),
    st.builds(
        lambda tail: bytes(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE))) + tail,
        st.binary(min_size=1, max_size=300),
    ),
)


def _well_formed(data: bytes) -> bool:
    """Whether ``data`` is a whole number of valid packets (no framing error possible)."""
    decoder = StreamDecoder()
    try:
        decoder.feed(data)
    except ProtocolError:
        return False
    return decoder.pending == 0


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=garbage, authenticate=st.booleans())
def test_random_bytes_close_the_peer_and_spare_everyone_else(live, data, authenticate):
    answers_before = live.answers
    peer = RawPeer(("127.0.0.1", live.server.port))
    try:
        if authenticate:
            peer.handshake()
        try:
            peer.send(data)
            peer.sock.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server may already have hung up on an early bad header
        replies, _ = peer.read_until_closed()
    finally:
        peer.close()
    # Reaching here means the server closed the connection (recv saw EOF or a reset).
    if not _well_formed(data):
        assert replies and isinstance(replies[-1], Error), replies
    assert live.wait_for_sessions(1) == 1, "bad peer's session outlived its connection"
    deadline = time.monotonic() + 2
    while live.answers == answers_before and time.monotonic() < deadline:
        time.sleep(0.002)
    assert not live.failures, live.failures
    assert live.answers > answers_before, "well-behaved client stopped getting answers"
