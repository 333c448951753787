"""TCP, Unix-socket and TLS sessions: round trips, authentication, and bad peers."""

from __future__ import annotations

import asyncio
import shutil
import socket
import ssl
import subprocess

import numpy as np
import pytest

from bridge import (
    Bye,
    ConnectionClosed,
    Control,
    Data,
    ErrorCode,
    Frame,
    Heartbeat,
    Hello,
    HelloStage,
    PixelFormat,
    ProtocolError,
    RemoteError,
    ServerOptions,
    connect_tcp,
    connect_unix,
    encode,
    serve_tcp,
    serve_unix,
)
from bridge import Error as ErrorPacket
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, RawPeer, checksum, feature_map, run


async def tcp_pair(handler=checksum, options: ServerOptions | None = None, keys=KEYS):
    server = await serve_tcp("127.0.0.1", 0, handler, keys=keys, options=options or ServerOptions())
    client = await connect_tcp(
        "127.0.0.1", server.port, device_id=DEVICE, key=KEY if keys is not None else None
    )
    return server, client


async def raw_exchange(port: int, send: bytes, handshake: bool = False):
    """Run a RawPeer in a worker thread: send bytes, half-close, read what comes back."""

    def exchange():
        peer = RawPeer(("127.0.0.1", port))
        try:
            if handshake:
                peer.handshake()
            peer.send(send)
            peer.sock.shutdown(socket.SHUT_WR)
            return peer.read_until_closed()
        finally:
            peer.close()

    return await asyncio.to_thread(exchange)


def test_tcp_request_returns_matching_action_with_timestamps():
    async def scenario():
        server, client = await tcp_pair()
        async with server, client:
            body = feature_map(3)
            data = Data(stream_id=5, seq=42, body=body)
            action = await client.request(data)
            assert action.value == int(body.data.sum())
            assert (action.stream_id, action.seq, action.t_send_ns) == (5, 42, data.t_send_ns)
            assert action.t_send_ns <= action.t_recv_ns <= action.t_reply_ns
            assert 0 <= action.server_ns <= action.round_trip_ns()
            assert [s.device_id for s in server.sessions] == [DEVICE]

    run(scenario())


def test_unix_socket_round_trip_with_frames_and_box_actions(tmp_path):
    def mean_colour(session, data):
        return data.body.data.reshape(-1, data.body.pixel_format.channels).mean(axis=0)

    async def scenario():
        path = tmp_path / "bridge.sock"
        server = await serve_unix(path, mean_colour, keys=KEYS)
        pixels = np.random.default_rng(0).integers(0, 256, (84, 84, 4), dtype=np.uint8)
        async with server:
            async with await connect_unix(path, device_id=DEVICE, key=KEY) as client:
                action = await client.request(Data(0, 1, Frame(pixels, PixelFormat.RGBA8)))
            assert action.value.dtype == np.float32
            np.testing.assert_allclose(action.value, pixels.reshape(-1, 4).mean(axis=0), rtol=1e-5)
        assert not path.exists()

    run(scenario())


def test_async_handler_answers_pipelined_requests_out_of_order():
    async def slow_double(session, data):
        await asyncio.sleep(0.001 * (20 - data.seq))
        return data.seq * 2

    async def scenario():
        server, client = await tcp_pair(slow_double)
        async with server, client:
            actions = await asyncio.gather(
                *(client.request(Data(1, seq, feature_map(seq))) for seq in range(20))
            )
            assert [a.value for a in actions] == [seq * 2 for seq in range(20)]

    run(scenario())


def test_heartbeat_is_echoed_and_control_reaches_its_handler():
    def control(session, packet):
        return Control("ack", {"command": packet.command, "device": session.device_id})

    async def scenario():
        server, client = await tcp_pair(options=ServerOptions(control_handler=control))
        async with server, client:
            await client.send(Heartbeat(1234))
            assert await client.recv() == Heartbeat(1234, echo=True)
            await client.send(Control("reset", {"stream": 2}))
            assert await client.recv() == Control("ack", {"command": "reset", "device": DEVICE})

    run(scenario())


def test_open_server_accepts_any_device_without_a_key():
    async def scenario():
        server, client = await tcp_pair(keys=None)
        async with server, client:
            assert (await client.request(Data(0, 0, feature_map()))).value > 0

    run(scenario())


def test_client_without_key_is_refused_by_a_keyed_server():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:
            with pytest.raises(ValueError, match="server requires a key"):
                await connect_tcp("127.0.0.1", server.port, device_id=DEVICE, key=None)

    run(scenario())


@pytest.mark.parametrize(("device_id", "key"), [(DEVICE, b"w" * 32), ("stranger", KEY)])
def test_wrong_key_or_unknown_device_is_rejected_while_others_continue(device_id, key):
    async def scenario():
        server, good = await tcp_pair()
        async with server, good:
            with pytest.raises(RemoteError) as info:
                await connect_tcp("127.0.0.1", server.port, device_id=device_id, key=key)
            assert info.value.code == ErrorCode.AUTH_FAILED
            assert (await good.request(Data(0, 1, feature_map()))).seq == 1
            await asyncio.sleep(0.05)
            assert len(server.sessions) == 1

    run(scenario())


def test_replayed_response_is_rejected():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def replay():
                first = RawPeer(("127.0.0.1", server.port))
                recorded = first.handshake()
                first.close()
                second = RawPeer(("127.0.0.1", server.port))
                second.send(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE)))
                challenge = second.recv_packet()
                second.send(recorded)
                return challenge, second.read_until_closed()

            challenge, (replies, clean) = await asyncio.to_thread(replay)
            assert challenge.stage == HelloStage.CHALLENGE
            assert [type(p) for p in replies] == [ErrorPacket]
            assert replies[0].code == ErrorCode.AUTH_FAILED
            assert clean

    run(scenario())


def test_second_response_in_one_session_is_rejected():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS) as server:

            def twice():
                peer = RawPeer(("127.0.0.1", server.port))
                response = peer.handshake()
                peer.send(response)
                return peer.read_until_closed()

            replies, _ = await asyncio.to_thread(twice)
            assert replies[-1].code == ErrorCode.UNEXPECTED_PACKET

    run(scenario())


def _header(ptype: int, length: int) -> bytes:
    return bytes([ptype]) + length.to_bytes(4, "big")


@pytest.mark.parametrize(
    ("handshake", "payload", "code", "message"),
    [
        (
            True,
            _header(2, 5000),
            ErrorCode.OVERSIZED,
            "payload length 5000 exceeds max_payload 4096",
        ),
        (False, _header(0x42, 0), ErrorCode.UNKNOWN_TYPE, "packet type 66"),
        (False, _header(7, 10) + b"abc", ErrorCode.MALFORMED, "stream ended inside a packet"),
        (False, bytes(encode(Data(0, 0, feature_map()))), ErrorCode.UNEXPECTED_PACKET, "DATA"),
        (
            False,
            bytes(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE, version=99))),
            ErrorCode.UNSUPPORTED_VERSION,
            "protocol version 99",
        ),
        (True, _header(2, 21) + b"\x00" * 20 + b"\x05", ErrorCode.MALFORMED, "observation kind 5"),
        (
            True,
            bytes(encode(Hello(HelloStage.CLIENT_HELLO, DEVICE))),
            ErrorCode.UNEXPECTED_PACKET,
            "HELLO",
        ),
    ],
    ids=[
        "oversized",
        "unknown-type",
        "truncated",
        "data-before-auth",
        "bad-version",
        "garbled-data",
        "hello-after-auth",
    ],
)
def test_bad_peer_gets_error_and_is_closed_while_good_client_continues(
    handshake, payload, code, message
):
    async def scenario():
        server, good = await tcp_pair(options=ServerOptions(max_payload=4096))
        async with server, good:
            replies, clean = await raw_exchange(server.port, payload, handshake=handshake)
            assert clean, "server reset the connection instead of closing it"
            assert isinstance(replies[-1], ErrorPacket)
            assert replies[-1].code == code
            assert message in replies[-1].message
            assert (await good.request(Data(0, 7, feature_map()))).seq == 7
            await asyncio.sleep(0.05)
            assert len(server.sessions) == 1

    run(scenario())


def test_peer_that_never_authenticates_times_out():
    async def scenario():
        options = ServerOptions(handshake_timeout=0.2)
        async with await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS, options=options) as srv:

            def silent():
                peer = RawPeer(("127.0.0.1", srv.port))
                return peer.read_until_closed()

            replies, _ = await asyncio.to_thread(silent)
            assert replies[-1].code == ErrorCode.TIMEOUT
            assert "handshake_timeout 0.2" in replies[-1].message

    run(scenario())


def test_idle_authenticated_peer_is_dropped():
    async def scenario():
        server, client = await tcp_pair(options=ServerOptions(idle_timeout=0.2))
        async with server, client:
            error = await client.recv()
            assert error.code == ErrorCode.TIMEOUT and "idle_timeout" in error.message
            with pytest.raises(ConnectionClosed):
                await client.recv()

    run(scenario())


def test_handler_crash_ends_only_that_session():
    def picky(session, data):
        if data.stream_id == 13:
            raise RuntimeError("boom")
        return 1

    async def scenario():
        server, victim = await tcp_pair(picky)
        other = await connect_tcp(
            "127.0.0.1", server.port, device_id="pi-02", key=bytes(range(32, 64))
        )
        async with server, victim, other:
            with pytest.raises(RemoteError) as info:
                await victim.request(Data(13, 0, feature_map()))
            assert info.value.code == ErrorCode.INTERNAL
            assert (await other.request(Data(1, 0, feature_map()))).value == 1

    run(scenario())


def test_client_enforces_its_own_max_payload():
    async def scenario():
        server = await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS)
        async with server:
            client = await connect_tcp(
                "127.0.0.1", server.port, device_id=DEVICE, key=KEY, max_payload=100
            )
            async with client:
                with pytest.raises(ProtocolError, match="exceeds max_payload 100"):
                    await client.request(Data(0, 0, feature_map()))

    run(scenario())


def test_server_close_says_bye_and_fails_pending_requests():
    never = asyncio.Event()

    async def stall(session, data):
        await never.wait()

    async def scenario():
        server, client = await tcp_pair(stall)
        pending = asyncio.ensure_future(client.request(Data(0, 0, feature_map())))
        await asyncio.sleep(0.05)
        server.close()
        await server.wait_closed()
        with pytest.raises(ConnectionClosed):
            await pending
        assert await client.recv() == Bye("server shutting down")
        with pytest.raises(ConnectionClosed):
            await client.recv()

    run(scenario())


def test_client_bye_ends_the_server_session():
    async def scenario():
        server, client = await tcp_pair()
        async with server:
            await client.close("done")
            for _ in range(50):
                if not server.sessions:
                    break
                await asyncio.sleep(0.01)
            assert not server.sessions
            with pytest.raises(ConnectionClosed):
                await client.send(Heartbeat())

    run(scenario())


@pytest.fixture(scope="module")
def tls_files(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not available")
    directory = tmp_path_factory.mktemp("tls")
    cert, key = directory / "cert.pem", directory / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        check=True,
        capture_output=True,
    )
    return cert, key


def test_tls_round_trip_and_untrusted_client_fails(tls_files):
    cert, key = tls_files
    server_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    server_ctx.load_cert_chain(cert, key)
    client_ctx = ssl.create_default_context(cafile=str(cert))

    async def scenario():
        server = await serve_tcp("127.0.0.1", 0, checksum, keys=KEYS, ssl_context=server_ctx)
        async with server:
            client = await connect_tcp(
                "127.0.0.1",
                server.port,
                device_id=DEVICE,
                key=KEY,
                ssl_context=client_ctx,
                server_hostname="localhost",
            )
            async with client:
                body = feature_map(9)
                assert (await client.request(Data(0, 0, body))).value == int(body.data.sum())
                assert client._write.__self__.get_extra_info("ssl_object") is not None
            with pytest.raises(ssl.SSLCertVerificationError):
                await connect_tcp(
                    "127.0.0.1",
                    server.port,
                    device_id=DEVICE,
                    key=KEY,
                    ssl_context=ssl.create_default_context(),
                    server_hostname="localhost",
                )

    run(scenario())
