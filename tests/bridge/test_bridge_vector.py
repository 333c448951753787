"""VECTOR observation bodies: construction, bytes, bit-exact values, bad lengths, transports."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from bridge import (
    Data,
    ObservationKind,
    PacketType,
    ProtocolError,
    Vector,
    connect_tcp,
    connect_udp,
    connect_unix,
    decode_datagram,
    decode_payload,
    encode,
    serve_tcp,
    serve_udp,
    serve_unix,
)
from tests.bridge.bridge_support import DEVICE, KEY, KEYS, run

DATA_HEAD = struct.Struct(">IQQ")


def roundtrip(body: Vector) -> Vector:
    wire = bytes(encode(Data(1, 2, body, 3)))
    return decode_payload(wire[0], wire[5:]).body


@pytest.mark.parametrize(
    "value",
    [np.arange(6, dtype=np.float64).reshape(2, 3), [1, 2, 3], np.array([True, False]), 2.5],
)
def test_numeric_input_is_flattened_to_float32(value):
    vector = Vector(value)
    assert vector.data.dtype == np.float32 and vector.data.ndim == 1
    np.testing.assert_array_equal(vector.data, np.asarray(value, np.float32).reshape(-1))


def test_float32_vector_is_not_copied_and_other_dtypes_are_refused():
    array = np.ones(4, np.float32)
    assert Vector(array).data is array
    with pytest.raises(ProtocolError, match="Vector dtype <U1 is not numeric"):
        Vector(np.array(["a"]))
    with pytest.raises(ProtocolError, match="complex"):
        Vector(np.ones(2, np.complex64))


def test_vector_wire_bytes_are_kind_count_then_big_endian_float32():
    wire = bytes(encode(Data(7, 8, Vector([1.0, -2.5]), 9)))
    payload = DATA_HEAD.pack(7, 8, 9) + struct.pack(">BI", 3, 2) + struct.pack(">ff", 1.0, -2.5)
    assert wire == struct.pack(">BI", PacketType.DATA, len(payload)) + payload
    assert ObservationKind.VECTOR == 3


def test_nan_payloads_signed_zero_and_infinities_survive_bit_for_bit():
    bits = np.array(
        [0x7FC00000, 0x7FA00001, 0xFFC12345, 0x7F800000, 0xFF800000, 0x80000000, 1, 0x7F7FFFFF],
        np.uint32,
    )
    decoded = roundtrip(Vector(bits.view(np.float32)))
    assert decoded.data.dtype == np.float32 and decoded.data.dtype.isnative
    np.testing.assert_array_equal(decoded.data.view(np.uint32), bits)


def test_decoded_vector_is_a_native_writable_copy():
    wire = bytes(encode(Data(0, 0, Vector(np.arange(5)), 0)))
    decoded = decode_datagram(wire).body
    assert decoded.data.flags.owndata and decoded.data.flags.writeable
    np.testing.assert_array_equal(decoded.data, np.arange(5, dtype=np.float32))


def test_empty_vector_is_allowed():
    wire = bytes(encode(Data(0, 0, Vector(np.zeros(0)), 0)))
    assert wire[-5:] == struct.pack(">BI", 3, 0)
    assert roundtrip(Vector([])).data.shape == (0,)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (struct.pack(">B", 3), "VECTOR body length 1 is shorter than its 5-byte head"),
        (struct.pack(">BI", 3, 2) + bytes(7), "VECTOR data length 7 does not match expected 8"),
        (struct.pack(">BI", 3, 2) + bytes(9), "VECTOR data length 9 does not match expected 8"),
        (struct.pack(">BI", 3, 0xFFFFFFFF), "VECTOR data length 0 does not match expected"),
        (struct.pack(">BI", 4, 0), "observation kind 4 is not one of 1..3"),
    ],
)
def test_malformed_vector_lengths_name_field_value_and_limit(body, message):
    with pytest.raises(ProtocolError, match=message):
        decode_payload(PacketType.DATA, DATA_HEAD.pack(0, 0, 0) + body)


def test_vector_larger_than_max_payload_is_refused_on_encode():
    with pytest.raises(ProtocolError, match="DATA payload length 4025 exceeds max_payload 4000"):
        encode(Data(0, 0, Vector(np.zeros(1000)), 0), max_payload=4000)


def doubled(session, data):
    """Action handler: the received vector times two, as a BOX action."""
    assert isinstance(data.body, Vector)
    return data.body.data * 2


async def assert_doubles(client) -> None:
    values = np.array([1.5, -0.0, np.inf, 1e38], np.float32)
    action = await client.request(Data(4, 1, Vector(values)), timeout=5.0)
    np.testing.assert_array_equal(action.value, values * 2)


def test_vector_round_trips_over_tcp():
    async def scenario():
        async with await serve_tcp("127.0.0.1", 0, doubled, keys=KEYS) as server:
            async with await connect_tcp("127.0.0.1", server.port, device_id=DEVICE, key=KEY) as c:
                await assert_doubles(c)

    run(scenario())


def test_vector_round_trips_over_unix_socket(tmp_path):
    path = tmp_path / "bridge.sock"

    async def scenario():
        async with await serve_unix(path, doubled, keys=KEYS):
            async with await connect_unix(path, device_id=DEVICE, key=KEY) as c:
                await assert_doubles(c)

    run(scenario())


def test_vector_round_trips_over_udp():
    async def scenario():
        async with await serve_udp("127.0.0.1", 0, doubled, keys=KEYS) as server:
            async with await connect_udp("127.0.0.1", server.port, device_id=DEVICE, key=KEY) as c:
                await assert_doubles(c)

    run(scenario())
