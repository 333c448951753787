"""Incremental stream decoding under arbitrary chunking, and its limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import (
    Action,
    Bye,
    Control,
    Data,
    ErrorCode,
    Heartbeat,
    Hello,
    HelloStage,
    ProtocolError,
    StreamDecoder,
    encode,
)
from tests.bridge.bridge_support import feature_map


def sample_packets(count: int) -> list:
    kinds = [
        lambda i: Data(i % 3, i, feature_map(i, (1 + i % 4, 3, 5)), i * 10),
        lambda i: Action(0, i, np.arange(i % 5, dtype=np.float32), 1, 2, 3),
        lambda i: Hello(HelloStage.CHALLENGE, f"dev{i}", bytes([i % 256]) * 32),
        lambda i: Heartbeat(i, echo=bool(i % 2)),
        lambda i: Control("set", {"i": i}),
        lambda i: Bye(str(i)),
    ]
    return [kinds[i % len(kinds)](i) for i in range(count)]


def describe(packet) -> tuple:
    """A comparable summary of a packet, arrays included."""
    if isinstance(packet, Data):
        return (
            "data",
            packet.stream_id,
            packet.seq,
            packet.t_send_ns,
            packet.body.data.tobytes(),
            packet.body.data.shape,
        )
    if isinstance(packet, Action):
        return ("action", packet.seq, np.asarray(packet.value).tobytes())
    return ("other", packet)


@settings(max_examples=60, deadline=None)
@given(
    count=st.integers(1, 12),
    cuts=st.lists(st.integers(0, 10_000), max_size=30),
    as_bytearray=st.booleans(),
)
def test_any_chunking_yields_the_same_packets(count, cuts, as_bytearray):
    packets = sample_packets(count)
    stream = b"".join(bytes(encode(p)) for p in packets)
    bounds = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    decoder = StreamDecoder()
    received = []
    for start, end in zip(bounds, bounds[1:], strict=False):
        chunk = stream[start:end]
        received.extend(decoder.feed(bytearray(chunk) if as_bytearray else chunk))
    assert decoder.pending == 0
    assert [describe(p) for p in received] == [describe(p) for p in packets]


def test_byte_at_a_time_keeps_the_partial_packet_pending():
    wire = bytes(encode(Bye("hello")))
    decoder = StreamDecoder()
    for i, byte in enumerate(wire[:-1]):
        assert decoder.feed(bytes([byte])) == []
        assert decoder.pending == i + 1
    assert decoder.feed(wire[-1:]) == [Bye("hello")]
    assert decoder.pending == 0


def test_decoded_arrays_survive_later_feeds():
    first, second = feature_map(1), feature_map(2)
    wire = bytes(encode(Data(0, 0, first, 0))) + bytes(encode(Data(0, 1, second, 0)))
    decoder = StreamDecoder()
    got = decoder.feed(wire[:7]) + decoder.feed(wire[7:-3])
    got += decoder.feed(wire[-3:])
    np.testing.assert_array_equal(got[0].body.data, first.data)
    np.testing.assert_array_equal(got[1].body.data, second.data)


def test_oversized_header_fails_before_the_payload_arrives():
    decoder = StreamDecoder(max_payload=1024)
    with pytest.raises(
        ProtocolError, match="payload length 20000000 exceeds max_payload 1024"
    ) as info:
        decoder.feed(bytes([2]) + (20_000_000).to_bytes(4, "big"))
    assert info.value.code == ErrorCode.OVERSIZED


def test_default_limit_is_the_module_maximum():
    with pytest.raises(ProtocolError, match="exceeds max_payload 16777216"):
        StreamDecoder().feed(bytes([2]) + (16 * 1024 * 1024 + 1).to_bytes(4, "big"))


def test_unknown_type_fails_at_the_header_and_poisons_the_decoder():
    decoder = StreamDecoder()
    with pytest.raises(ProtocolError) as info:
        decoder.feed(bytes([0x42, 0, 0, 0, 0]))
    assert info.value.code == ErrorCode.UNKNOWN_TYPE
    with pytest.raises(ProtocolError):
        decoder.feed(bytes(encode(Bye())))


def test_limit_must_be_within_the_protocol_maximum():
    with pytest.raises(ValueError, match="max_payload 0"):
        StreamDecoder(max_payload=0)
    with pytest.raises(ValueError, match="max_payload 16777217"):
        StreamDecoder(max_payload=16 * 1024 * 1024 + 1)
