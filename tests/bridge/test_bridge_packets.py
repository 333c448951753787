"""Packet and codec round trips, exact byte layout, and encode/decode errors."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from bridge import (
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    Action,
    Bye,
    Control,
    Data,
    Error,
    ErrorCode,
    FeatureMap,
    Frame,
    Heartbeat,
    Hello,
    HelloStage,
    PacketType,
    PixelFormat,
    ProtocolError,
    decode_datagram,
    decode_payload,
    encode,
)
from tests.bridge.bridge_support import feature_map


def roundtrip(packet):
    wire = bytes(encode(packet))
    ptype, length = struct.unpack_from(">BI", wire)
    assert length == len(wire) - 5
    return decode_payload(ptype, wire[5:])


@pytest.mark.parametrize(
    "packet",
    [
        Hello(HelloStage.CLIENT_HELLO, "pi-01"),
        Hello(HelloStage.CHALLENGE, "pi-01", bytes(range(32))),
        Hello(HelloStage.RESPONSE, "pi-01", b"\xff" * 32, version=7),
        Hello(HelloStage.ACCEPT, "ünïcode"),
        Heartbeat(123456789, echo=False),
        Heartbeat(2**64 - 1, echo=True),
        Control("reset", {"stream": 3, "why": "test"}),
        Control("pause"),
        Error(ErrorCode.OVERSIZED, "too big"),
        Error(999, ""),
        Bye("done"),
        Bye(),
    ],
)
def test_simple_packets_round_trip(packet):
    assert roundtrip(packet) == packet


def test_feature_map_data_round_trip_is_exact_and_zero_copy():
    body = feature_map(1, (12, 21, 21))
    packet = Data(stream_id=7, seq=2**40, body=body, t_send_ns=987654321)
    decoded = roundtrip(packet)
    assert (decoded.stream_id, decoded.seq, decoded.t_send_ns) == (7, 2**40, 987654321)
    assert isinstance(decoded.body, FeatureMap)
    assert decoded.body.data.dtype == np.uint8
    np.testing.assert_array_equal(decoded.body.data, body.data)
    assert decoded.body.scale == pytest.approx(0.05)
    # The array views the received bytes: no copy, and therefore read-only.
    assert not decoded.body.data.flags.owndata
    assert not decoded.body.data.flags.writeable
    np.testing.assert_allclose(decoded.body.dequantize(), body.data * np.float32(0.05), rtol=1e-6)


def test_non_contiguous_feature_map_is_encoded_in_logical_order():
    base = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(4, 3, 2)
    body = FeatureMap(base.transpose(2, 1, 0), 1.0)
    np.testing.assert_array_equal(roundtrip(Data(0, 0, body, 0)).body.data, body.data)


@pytest.mark.parametrize("fmt", list(PixelFormat))
def test_frame_round_trip_every_pixel_format(fmt):
    rng = np.random.default_rng(fmt.value)
    pixels = rng.integers(0, 256, (5, 9, fmt.channels), dtype=np.uint8)
    decoded = roundtrip(Data(1, 2, Frame(pixels, fmt), 3))
    assert decoded.body.pixel_format is fmt
    np.testing.assert_array_equal(decoded.body.data, pixels)


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (3, 3),
        (-(2**63), -(2**63)),
        (np.int64(5), 5),
        (np.array(4), 4),
        (np.array([1, -2, 3], dtype=np.int32), np.array([1, -2, 3], dtype=np.int64)),
        (np.array([0.5, -1.25], dtype=np.float64), np.array([0.5, -1.25], dtype=np.float32)),
        (np.zeros(0, dtype=np.float32), np.zeros(0, dtype=np.float32)),
    ],
)
def test_action_values_round_trip(value, expected):
    decoded = roundtrip(Action(4, 9, value, 1, 2, 5))
    assert (decoded.stream_id, decoded.seq) == (4, 9)
    assert (decoded.t_send_ns, decoded.t_recv_ns, decoded.t_reply_ns) == (1, 2, 5)
    assert decoded.server_ns == 3
    if isinstance(expected, int):
        assert decoded.value == expected and isinstance(decoded.value, int)
    else:
        assert decoded.value.dtype == expected.dtype
        np.testing.assert_array_equal(decoded.value, expected)


def test_header_and_data_layout_are_big_endian_byte_for_byte():
    body = FeatureMap(np.array([[[1, 2]]], dtype=np.uint8), 0.5)
    wire = bytes(encode(Data(stream_id=1, seq=2, body=body, t_send_ns=3)))
    expected = (
        bytes([PacketType.DATA])
        + (20 + 11 + 2).to_bytes(4, "big")
        + (1).to_bytes(4, "big")
        + (2).to_bytes(8, "big")
        + (3).to_bytes(8, "big")
        + bytes([1])
        + (1).to_bytes(2, "big")
        + (1).to_bytes(2, "big")
        + (2).to_bytes(2, "big")
        + struct.pack(">f", 0.5)
        + b"\x01\x02"
    )
    assert wire == expected


def test_hello_layout_byte_for_byte():
    wire = bytes(encode(Hello(HelloStage.RESPONSE, "ab", b"\x09\x08")))
    assert wire == bytes([1, 0, 0, 0, 9, 0, PROTOCOL_VERSION, 3, 2]) + b"ab" + bytes([2, 9, 8])


def test_encode_refuses_payload_over_limit_with_a_clear_message():
    body = FeatureMap(np.zeros((1, 40, 40), dtype=np.uint8), 1.0)
    with pytest.raises(ProtocolError, match=r"payload length 1631 exceeds max_payload 1000"):
        encode(Data(0, 0, body, 0), max_payload=1000)
    assert len(encode(Data(0, 0, body, 0), max_payload=1631)) == 1636
    assert MAX_PAYLOAD == 16 * 1024 * 1024


@pytest.mark.parametrize(
    ("packet", "message"),
    [
        (Data(0, 0, FeatureMap(np.zeros((2, 2), np.uint8), 1.0)), r"shape \(2, 2\)"),
        (Data(0, 0, FeatureMap(np.zeros((1, 2, 2), np.float32), 1.0)), "dtype float32"),
        (Data(0, 0, FeatureMap(np.zeros((1, 70000, 1), np.uint8), 1.0)), "H=70000 exceeds"),
        (Data(0, 0, Frame(np.zeros((2, 2, 3), np.uint8), PixelFormat.RGBA8)), "RGBA8"),
        (Data(-1, 0, FeatureMap(np.zeros((1, 1, 1), np.uint8), 1.0)), "out of range"),
        (Action(0, 0, np.array(["a"]), 0, 0, 0), "neither integer nor float"),
        (Hello(HelloStage.CLIENT_HELLO, "x" * 256), "device_id length 256 exceeds 255"),
    ],
)
def test_encode_rejects_values_that_do_not_fit(packet, message):
    with pytest.raises(ProtocolError, match=message):
        encode(packet)


def test_encode_rejects_non_packets():
    with pytest.raises(TypeError, match="not a bridge packet"):
        encode("hello")  # type: ignore[arg-type]


def _payload(packet) -> bytes:
    return bytes(encode(packet))[5:]


@pytest.mark.parametrize(
    ("ptype", "payload", "message"),
    [
        (PacketType.DATA, _payload(Data(0, 0, feature_map()))[:-1], "does not match expected"),
        (PacketType.DATA, b"\x00" * 10, "DATA payload length 10 is shorter than minimum 20"),
        (PacketType.DATA, b"\x00" * 20 + b"\x09", "observation kind 9"),
        (PacketType.ACTION, _payload(Action(0, 0, 1, 0, 0, 0)) + b"\x00", "DISCRETE action"),
        (PacketType.ACTION, b"\x00" * 36 + b"\x07", "action kind 7"),
        (PacketType.HELLO, bytes([0, 1, 9, 0, 0]), "HELLO stage 9"),
        (PacketType.HELLO, bytes([0, 1, 1, 5, 0]), "HELLO payload length 5"),
        (PacketType.HELLO, bytes([0, 1, 1, 1, 0xFF, 0]), "not valid UTF-8"),
        (PacketType.HEARTBEAT, b"\x00" * 8 + b"\x02", "echo flag 2"),
        (PacketType.CONTROL, b"\x01x[1]", "JSON list, not an object"),
        (PacketType.CONTROL, b"\x01x{", "not JSON"),
        (9, b"", "packet type 9 is not one of 1..7"),
    ],
)
def test_decode_rejects_malformed_payloads(ptype, payload, message):
    with pytest.raises(ProtocolError, match=message):
        decode_payload(ptype, payload)


def test_datagram_must_hold_exactly_one_packet():
    wire = bytes(encode(Bye("x")))
    assert decode_datagram(wire) == Bye("x")
    with pytest.raises(ProtocolError, match="does not match header length"):
        decode_datagram(wire + b"\x00")
    with pytest.raises(ProtocolError, match="shorter than header size 5"):
        decode_datagram(wire[:3])
    with pytest.raises(ProtocolError) as info:
        decode_datagram(bytes([2]) + (2000).to_bytes(4, "big"), max_payload=1000)
    assert info.value.code == ErrorCode.OVERSIZED
    assert isinstance(info.value, ValueError)
