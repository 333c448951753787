"""A client written from docs/protocol.md alone interoperates with the bridge server.

``DocClient`` uses only the standard library (socket, struct, hmac, hashlib) and the byte
layouts the document gives; only the tests around it use ``bridge``: to run the server,
and to check the document's byte examples against the encoder.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import socket
import struct
from pathlib import Path

import numpy as np

from bridge import (
    BundleClaim,
    Data,
    Error,
    FeatureMap,
    Hello,
    HelloStage,
    ServerOptions,
    Vector,
    auth_response,
    encode,
    serve_tcp,
)
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, run

# --- the client: docs/protocol.md, nothing else -------------------------------------

HELLO, DATA, ACTION, HEARTBEAT, CONTROL, ERROR, BYE = range(1, 8)
CLIENT_HELLO, CHALLENGE, RESPONSE, ACCEPT = range(1, 5)
HEADER = struct.Struct(">BI")  # type, payload length
VERSION = 1


class DocClient:
    """A blocking bridge client over TCP."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.buffer = b""

    def close(self) -> None:
        self.sock.close()

    def send(self, ptype: int, payload: bytes) -> None:
        self.sock.sendall(HEADER.pack(ptype, len(payload)) + payload)

    def _read_exactly(self, n: int) -> bytes | None:
        while len(self.buffer) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                return None
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def recv(self) -> tuple[int, bytes] | None:
        """The next packet as (type, payload), or None at the end of the stream."""
        header = self._read_exactly(HEADER.size)
        if header is None:
            return None
        ptype, length = HEADER.unpack(header)
        payload = self._read_exactly(length)
        assert payload is not None, "stream ended inside a packet"
        return ptype, payload

    # HELLO: version u16, stage u8, id_len u8, device_id, token_len u8, token.
    def send_hello(self, stage: int, device_id: str, token: bytes = b"") -> None:
        raw_id = device_id.encode()
        payload = struct.pack(">HBB", VERSION, stage, len(raw_id)) + raw_id
        self.send(HELLO, payload + struct.pack(">B", len(token)) + token)

    @staticmethod
    def parse_hello(payload: bytes) -> tuple[int, int, str, bytes]:
        version, stage, id_len = struct.unpack_from(">HBB", payload)
        device_id = payload[4 : 4 + id_len].decode()
        token_len = payload[4 + id_len]
        token = payload[5 + id_len :]
        assert len(token) == token_len
        return version, stage, device_id, token

    # Bundle claim (the CLIENT_HELLO's token): 1, the 32-byte encoder hash, u8 length, profile.
    @staticmethod
    def bundle_claim(encoder_hash: str, profile: str) -> bytes:
        raw = profile.encode()
        return struct.pack(">B32sB", 1, bytes.fromhex(encoder_hash), len(raw)) + raw

    # Encoder hash: sha256 of the canonical JSON of {"spec": ..., "weights": sha256 hex}.
    @staticmethod
    def encoder_hash(bundle_dir: Path) -> str:
        manifest = json.loads((bundle_dir / "manifest.json").read_text())
        weights = manifest["files"][manifest["weights"]]
        text = json.dumps({"spec": manifest["encoder"], "weights": weights}, sort_keys=True,
                          separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def handshake(self, device_id: str, key: bytes | None,
                  token: bytes = b"") -> tuple[int, bytes]:
        """Run the handshake; returns the final packet (ACCEPT's HELLO, or an ERROR)."""
        self.send_hello(CLIENT_HELLO, device_id, token)
        ptype, payload = self.recv()
        if ptype == HELLO and self.parse_hello(payload)[1] == CHALLENGE:
            nonce = self.parse_hello(payload)[3]
            message = nonce + device_id.encode() + struct.pack(">H", VERSION)
            mac = hmac.new(key, message, hashlib.sha256).digest()
            self.send_hello(RESPONSE, device_id, mac)
            ptype, payload = self.recv()
        return ptype, payload

    # DATA: stream_id u32, seq u64, t_send_ns u64, then the observation.
    def send_data(self, stream_id: int, seq: int, t_send_ns: int, body: bytes) -> None:
        self.send(DATA, struct.pack(">IQQ", stream_id, seq, t_send_ns) + body)

    @staticmethod
    def features(c: int, h: int, w: int, scale: float, data: bytes) -> bytes:
        assert len(data) == c * h * w
        return struct.pack(">BHHHf", 1, c, h, w, scale) + data

    @staticmethod
    def vector(values: list[float]) -> bytes:
        return struct.pack(">BI", 3, len(values)) + struct.pack(f">{len(values)}f", *values)

    @staticmethod
    def parse_action(payload: bytes) -> tuple[int, int, int, int, int, object]:
        """(stream_id, seq, t_send_ns, t_recv_ns, t_reply_ns, value)."""
        head = struct.unpack_from(">IQQQQ", payload)
        kind = payload[36]
        if kind == 1:
            (value,) = struct.unpack_from(">q", payload, 37)
            assert len(payload) == 45
        else:
            (n,) = struct.unpack_from(">I", payload, 37)
            code, size = {2: ("q", 8), 3: ("f", 4)}[kind]
            assert len(payload) == 41 + size * n
            value = list(struct.unpack_from(f">{n}{code}", payload, 41))
        return (*head, value)


# --- the test: a real bridge server ---------------------------------------------------


def echo(session, data):
    """Feature bytes come back as a MULTI_DISCRETE action, vectors as a BOX action."""
    if isinstance(data.body, FeatureMap):
        return data.body.data.reshape(-1).astype(np.int64)
    assert isinstance(data.body, Vector)
    return data.body.data


def conversation(port: int) -> dict[str, object]:
    client = DocClient(port)
    try:
        seen: dict[str, object] = {}
        ptype, payload = client.handshake(DEVICE, KEY)
        assert ptype == HELLO
        seen["accept"] = client.parse_hello(payload)

        client.send_data(7, 1, 1000, client.features(2, 2, 3, 0.5, bytes(range(12))))
        ptype, payload = client.recv()
        assert ptype == ACTION
        seen["features"] = client.parse_action(payload)

        client.send_data(8, 2, 2000, client.vector([1.5, -2.0, float("inf"), 0.0]))
        ptype, payload = client.recv()
        assert ptype == ACTION
        seen["vector"] = client.parse_action(payload)

        client.send_data(8, 3, 3000, client.vector([]))
        seen["empty"] = client.parse_action(client.recv()[1])

        # HEARTBEAT: t_ns u64, echo u8 (0 probe, 1 reply).
        client.send(HEARTBEAT, struct.pack(">QB", 123456789, 0))
        ptype, payload = client.recv()
        seen["heartbeat"] = (ptype, struct.unpack(">QB", payload))

        client.send(BYE, b"done")
        seen["bye"] = client.recv()
        seen["after_bye"] = client.recv()
        return seen
    finally:
        client.close()


def test_client_from_the_document_runs_a_whole_session():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, echo, keys=KEYS) as server:
            return await asyncio.to_thread(conversation, server.port)

    seen = run(scenario())
    assert seen["accept"] == (1, ACCEPT, DEVICE, b"")

    stream, seq, t_send, t_recv, t_reply, value = seen["features"]
    assert (stream, seq, t_send, value) == (7, 1, 1000, list(range(12)))
    assert t_recv <= t_reply

    stream, seq, t_send, _, _, value = seen["vector"]
    assert (stream, seq, t_send, value) == (8, 2, 2000, [1.5, -2.0, float("inf"), 0.0])
    assert seen["empty"][1:3] + (seen["empty"][5],) == (3, 3000, [])

    assert seen["heartbeat"] == (HEARTBEAT, (123456789, 1))
    assert seen["bye"][0] == BYE
    assert seen["after_bye"] is None


def handshake_only(port: int, device_id: str, key: bytes | None) -> tuple[int, bytes]:
    client = DocClient(port)
    try:
        return client.handshake(device_id, key)
    finally:
        client.close()


def test_client_from_the_document_sees_auth_failure_and_open_servers():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, echo, keys=KEYS) as server:
            refused = await asyncio.to_thread(handshake_only, server.port, DEVICE, b"x" * 32)
        async with await serve_tcp("127.0.0.1", 0, echo, keys=None) as server:
            open_accept = await asyncio.to_thread(handshake_only, server.port, "anyone", None)
        return refused, open_accept

    (error_type, error_payload), (hello_type, hello_payload) = run(scenario())
    # ERROR: code u16, then a UTF-8 message; 5 is AUTH_FAILED.
    assert error_type == ERROR
    assert struct.unpack_from(">H", error_payload)[0] == 5
    assert "authentication failed" in error_payload[2:].decode()
    assert hello_type == HELLO
    assert DocClient.parse_hello(hello_payload) == (1, ACCEPT, "anyone", b"")


SERVED = "9a8b7c6d5e4f" + "ab" * 26  # the encoder hash the server below serves


def served_bundle_only(device_id: str, peer: str, bundle: BundleClaim | None) -> Error | None:
    """An admission check as `pinfactory serve` has one: refuses another encoder's claim."""
    if bundle is None or bundle.encoder == SERVED:
        return None
    return Error(9, f"bundle refused: the device's encoder {bundle.short} ({bundle.profile} "
                    f"bundle) is not encoder {SERVED[:12]}")


def claim_then_data(port: int, token: bytes) -> tuple[tuple[int, bytes], tuple[int, bytes]]:
    client = DocClient(port)
    try:
        answer = client.handshake(DEVICE, KEY, token)
        if answer[0] != HELLO:
            return answer, (0, b"")
        client.send_data(1, 1, 10, client.vector([2.0]))
        return answer, client.recv()
    finally:
        client.close()


def test_client_from_the_document_announces_its_bundle_and_is_refused_or_served():
    other = "3f2a9c1b0d4e" + "cd" * 26

    async def scenario():
        options = ServerOptions(admit=served_bundle_only)
        async with await serve_tcp("127.0.0.1", 0, echo, keys=KEYS, options=options) as server:
            return [await asyncio.to_thread(claim_then_data, server.port, token) for token in (
                DocClient.bundle_claim(SERVED, "llvmpipe"),  # this run's bundle
                DocClient.bundle_claim(other, "pi-zero-2w"),  # another run's
                b"",  # a device from before claims: served
                bytes(32))]  # UDP-style zero padding: no claim either

    (served, action), (refused, nothing), (old, old_action), (padded, _) = run(scenario())
    assert served[0] == HELLO and DocClient.parse_hello(served[1])[1] == ACCEPT
    assert action[0] == ACTION and DocClient.parse_action(action[1])[5] == [2.0]
    # ERROR instead of ACCEPT: code 9 BUNDLE_REFUSED, one line naming both hashes (12 digits)
    assert refused[0] == ERROR and struct.unpack_from(">H", refused[1])[0] == 9
    message = refused[1][2:].decode()
    assert "3f2a9c1b0d4e (pi-zero-2w bundle)" in message and "9a8b7c6d5e4f" in message
    assert "\n" not in message and nothing == (0, b"")
    assert old[0] == HELLO and old_action[0] == ACTION
    assert padded[0] == HELLO and DocClient.parse_hello(padded[1])[1] == ACCEPT


def test_the_documented_encoder_hash_is_the_one_of_the_run_and_of_its_bundles(tmp_path):
    from shaders.compiler import compile_encoder
    from shaders.encoder_file import EncoderFile, bundle_encoder_hash
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    spec = get_preset("miniconv-4")
    EncoderFile(spec, random_weights(spec, np.random.default_rng(3))).save(tmp_path / "run")
    run_file = EncoderFile.load(tmp_path / "run")
    hashes = set()
    for profile in ("llvmpipe", "pi-zero-2w"):
        bundle = compile_encoder(run_file.spec, run_file.weights, profile)
        bundle.write(tmp_path / profile)
        hashes |= {DocClient.encoder_hash(tmp_path / profile),
                   bundle_encoder_hash(bundle.manifest)}
    assert hashes == {run_file.encoder_hash}
    other = EncoderFile(spec, random_weights(spec, np.random.default_rng(4)))
    assert other.encoder_hash != run_file.encoder_hash  # another seed, another hash


DOC = Path(__file__).parents[2] / "docs" / "protocol.md"
DOC_MAC = "4f5793775bde0d1209466b2624620d769ea060fee359dfcb359c41a931dd45e0"


def test_byte_examples_in_the_document_match_the_implementation():
    doc = " ".join(DOC.read_text().split())

    def documented(wire: bytes | bytearray, spaced: str) -> None:
        assert spaced in doc
        assert bytes(wire).hex() == spaced.replace(" ", "")

    pi = "pi-01"
    documented(encode(Hello(HelloStage.CLIENT_HELLO, pi)), "01 0000000a 0001 01 05 70692d3031 00")
    documented(encode(Hello(HelloStage.ACCEPT, pi)), "01 0000000a 0001 04 05 70692d3031 00")
    challenge = encode(Hello(HelloStage.CHALLENGE, pi, bytes(32)))
    documented(challenge[:-32], "01 0000002a 0001 02 05 70692d3031 20")
    documented(encode(Data(0, 0, Vector([1.0, -2.5]), 0))[25:], "03 00000002 3f800000 c0200000")
    documented(auth_response(bytes(range(32)), bytes(32), pi, 1), DOC_MAC)
    claim = BundleClaim(bytes(range(32)).hex(), "llvmpipe").to_token()
    assert claim == DocClient.bundle_claim(bytes(range(32)).hex(), "llvmpipe")
    hello = encode(Hello(HelloStage.CLIENT_HELLO, pi, claim))
    documented(hello[:16], "01 00000034 0001 01 05 70692d3031 2a 01")
    assert hello[16:48] == bytes(range(32))
    documented(hello[48:], "08 6c6c766d70697065")
