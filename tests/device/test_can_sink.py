"""CAN actuator sink on python-can's virtual bus: frame bytes, rate limit, error frames."""

import time
import uuid

import can
import pytest

from device.can_sink import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_RESTARTED,
    BusState,
    CanBusOffError,
    CanSink,
    CanSinkConfig,
    FrameSpec,
    SignalSpec,
    can_config_from_mapping,
    frames_from_dbc,
    load_can_config,
)
from tests.device.run_support import CAN_DRIVE_TABLE

DRIVE = FrameSpec(
    "drive",
    0x100,
    (
        SignalSpec("throttle", format="<h", scale=0.001, minimum=-1.0, maximum=1.0),
        SignalSpec("steer", format=">h", byte_offset=2, scale=0.01),
    ),
    length=4,
    safe={"throttle": 0.0, "steer": 0.0},
)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def channel():
    return f"pf-test-{uuid.uuid4().hex}"


@pytest.fixture
def peer(channel):
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def open_sink(channel, *frames, clock=time.monotonic):
    config = CanSinkConfig(frames=frames, interface="virtual", channel=channel)
    return CanSink(config, clock=clock)


def received(peer, n):
    out = [peer.recv(timeout=1.0) for _ in range(n)]
    assert all(m is not None for m in out)
    assert peer.recv(timeout=0.01) is None
    return out


def wait_for(cond, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_struct_fields_scale_and_endianness(channel, peer):
    with open_sink(channel, DRIVE) as sink:
        sink.send({"throttle": 0.5, "steer": -1.5})
        (msg,) = received(peer, 1)
    assert msg.arbitration_id == 0x100 and not msg.is_extended_id
    assert bytes(msg.data) == bytes.fromhex("f401ff6a")  # 500 LE, -150 BE


def test_intel_bit_fields_on_a_29_bit_id(channel, peer):
    frame = FrameSpec(
        "pgn",
        0x18FF0010,
        (
            SignalSpec("a", start_bit=4, length=12),
            SignalSpec("b", start_bit=16, length=3, signed=True),
        ),
        extended=True,
    )
    with open_sink(channel, frame) as sink:
        sink.send({"a": 0xABC, "b": -1})
        (msg,) = received(peer, 1)
    assert msg.is_extended_id and msg.arbitration_id == 0x18FF0010
    assert bytes(msg.data) == bytes.fromhex("c0ab070000000000")


def test_motorola_bit_fields_use_dbc_numbering(channel, peer):
    frame = FrameSpec(
        "m",
        0x7FF,
        (
            SignalSpec("word", start_bit=7, length=16, byte_order="big"),
            SignalSpec("byte", start_bit=19, length=8, byte_order="big"),
        ),
        length=4,
    )
    with open_sink(channel, frame) as sink:
        sink.send({"word": 0x1234, "byte": 0xA5})
        (msg,) = received(peer, 1)
    # word: bytes 0-1 MSB first; byte: MSB at byte 2 bit 3, then byte 3 bits 7..4.
    assert bytes(msg.data) == bytes.fromhex("12340a50")


def test_sequence_actions_by_index_and_offset(channel, peer):
    frame = FrameSpec(
        "servo",
        0x200,
        (SignalSpec("angle", format="B", scale=0.5, offset=-60.0, action=1),),
        length=1,
    )
    with open_sink(channel, frame) as sink:
        sink.send([0.9, 0.0])  # (0 - -60) / 0.5 = 120
        (msg,) = received(peer, 1)
    assert bytes(msg.data) == bytes([120])


def test_clamping_is_counted_per_signal(channel, peer):
    nibble = FrameSpec("n", 0x300, (SignalSpec("v", start_bit=0, length=4),), length=1)
    with open_sink(channel, DRIVE, nibble) as sink:
        sink.send({"throttle": 2.0, "steer": 0.0})
        sink.send({"v": 20})
        sink.send({"v": 3})
        msgs = received(peer, 3)
        assert sink.stats.saturated == {"drive.throttle": 1, "n.v": 1}
    assert bytes(msgs[0].data)[:2] == (1000).to_bytes(2, "little")
    assert [bytes(m.data) for m in msgs[1:]] == [b"\x0f", b"\x03"]


def test_non_finite_action_is_refused(channel):
    with open_sink(channel, DRIVE) as sink, pytest.raises(ValueError, match="throttle"):
        sink.send({"throttle": float("nan")})


def test_rate_limit_coalesces_to_the_newest_action(channel, peer):
    clock = Clock()
    frame = FrameSpec(
        "drive", 0x100, (SignalSpec("throttle", format="<h"),), length=2, min_interval_s=0.1
    )
    with open_sink(channel, frame, clock=clock) as sink:
        assert len(sink.send({"throttle": 1})) == 1
        clock.t = 0.02
        assert sink.send({"throttle": 2}) == []
        clock.t = 0.05
        assert sink.send({"throttle": 3}) == []
        assert sink.poll() == []
        clock.t = 0.1
        assert len(sink.poll()) == 1
        assert sink.poll() == []
        assert sink.stats.sent == 2 and sink.stats.coalesced == 1
        msgs = received(peer, 2)
    assert [int.from_bytes(m.data, "little") for m in msgs] == [1, 3]


def test_frames_are_limited_independently(channel, peer):
    clock = Clock()
    a = FrameSpec("a", 0x10, (SignalSpec("x", format="B"),), length=1, min_interval_s=1.0)
    b = FrameSpec("b", 0x11, (SignalSpec("y", format="B"),), length=1)
    with open_sink(channel, a, b, clock=clock) as sink:
        sink.send({"x": 1, "y": 1})
        clock.t = 0.5
        sent = sink.send({"x": 2, "y": 2})
        received(peer, 3)
    assert [m.arbitration_id for m in sent] == [0x11]


def test_bus_off_refuses_sends_until_recover(channel, peer):
    with open_sink(channel, DRIVE) as sink:
        peer.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, data=bytes(8)))
        assert wait_for(lambda: sink.state is BusState.BUS_OFF)
        assert sink.stats.error_frames == 1 and sink.stats.bus_off_events == 1
        with pytest.raises(CanBusOffError, match="bus-off.*recover"):
            sink.send({"throttle": 0.1})
        sink.recover()
        assert sink.state is BusState.ACTIVE
        sink.send({"throttle": 0.1, "steer": 0.0})
        (msg,) = received(peer, 1)
        assert bytes(msg.data) == bytes.fromhex("64000000")


def test_controller_error_passive_and_restart(channel, peer):
    with open_sink(channel, DRIVE) as sink:
        passive = bytes([0, 0x20, 0, 0, 0, 0, 0, 0])
        peer.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_CRTL, data=passive))
        assert wait_for(lambda: sink.state is BusState.PASSIVE)
        sink.send({"throttle": 0.0})  # error passive still transmits
        peer.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_RESTARTED, data=bytes(8)))
        assert wait_for(lambda: sink.state is BusState.ACTIVE)
        assert sink.stats.error_frames == 2
        received(peer, 1)


def test_close_sends_the_safe_frame(channel, peer):
    sink = open_sink(channel, DRIVE)
    sink.send({"throttle": 0.7, "steer": 3.0})
    sink.close()
    msgs = received(peer, 2)
    assert bytes(msgs[-1].data) == bytes(4)
    assert sink.state is BusState.CLOSED
    with pytest.raises(RuntimeError, match="closed"):
        sink.send({"throttle": 0.1})


def test_close_when_bus_off_skips_the_safe_frame(channel, peer):
    sink = open_sink(channel, DRIVE)
    peer.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, data=bytes(8)))
    assert wait_for(lambda: sink.state is BusState.BUS_OFF)
    assert sink.close() == []
    assert peer.recv(timeout=0.05) is None


@pytest.mark.parametrize(
    "frame, match",
    [
        (
            dict(arbitration_id=0x800),
            r"frames\[0\]\.arbitration_id = 0x800 out of range 0x0\.\.0x7FF",
        ),
        (
            dict(arbitration_id=0x20000000, extended=True),
            r"0x20000000 out of range 0x0\.\.0x1FFFFFFF",
        ),
        (dict(length=9), r"frames\[0\]\.length = 9 out of range 0\.\.8"),
        (dict(min_interval_s=-1), r"min_interval_s = -1\.0 must be >= 0"),
        (dict(safe={"nope": 0}), r"safe names 'nope'"),
        (
            dict(signals=[{"name": "x", "format": "<h", "byte_offset": 7}]),
            r"signals\[0\]\.byte_offset = 7 out of range 0\.\.6",
        ),
        (dict(signals=[{"name": "x", "format": "<s"}]), r"signals\[0\]\.format = '<s'"),
        (dict(signals=[{"name": "x", "start_bit": 60, "length": 8}]), r"outside the 8-byte frame"),
        (dict(signals=[{"name": "x", "start_bit": 0, "length": 65}]), r"length = 65 out of range"),
        (dict(signals=[{"name": "x", "format": "B", "scale": 0}]), r"scale must not be 0"),
        (
            dict(signals=[{"name": "x", "format": "B", "minimum": 2, "maximum": 1}]),
            r"minimum = 2\.0 is above maximum = 1\.0",
        ),
        (
            dict(
                signals=[{"name": "x", "format": "B"}, {"name": "y", "start_bit": 7, "length": 2}]
            ),
            r"signals\[1\] \('y'\) overlaps 'x' at bit 7",
        ),
        (dict(signals=[{"name": "x"}]), r"exactly one of format"),
        (
            dict(signals=[{"name": "x", "format": "B", "bits": 3}]),
            r"\[can\.frames\[0\]\.signals\[0\]\] bits: unknown key; known: name, format",
        ),
    ],
)
def test_bad_config_names_field_and_value(frame, match):
    table = {
        "interface": "virtual",
        "frames": [{"name": "f", "arbitration_id": 0x10, **frame}],
    }
    table["frames"][0].setdefault("signals", [{"name": "x", "format": "B"}])
    with pytest.raises(ValueError, match=match):
        can_config_from_mapping(table)


def test_duplicate_ids_and_bitrate_are_checked():
    f = {"arbitration_id": 0x10, "signals": [{"name": "x", "format": "B"}]}
    with pytest.raises(ValueError, match=r"frames\[1\]\.arbitration_id = 0x10 is also used by"):
        can_config_from_mapping({"frames": [{"name": "a", **f}, {"name": "b", **f}]})
    with pytest.raises(ValueError, match=r"\[can\] bitrate = 5: expected an integer 10000\.\."):
        can_config_from_mapping({"bitrate": 5, "frames": [{"name": "a", **f}]})


def test_load_toml_and_send(tmp_path, channel, peer):
    path = tmp_path / "device.toml"
    path.write_text(CAN_DRIVE_TABLE.format(channel=channel))
    config = load_can_config(path)
    with CanSink(config) as sink:
        sink.send([-0.25])
    msgs = received(peer, 2)
    assert [bytes(m.data) for m in msgs] == [(-25).to_bytes(2, "little", signed=True), bytes(2)]
    (tmp_path / "bad.toml").write_text("[can]\nframes = []\n")
    with pytest.raises(ValueError, match=r"bad\.toml: can\.frames is empty"):
        load_can_config(tmp_path / "bad.toml")


def test_dbc_without_cantools_is_a_clear_error(tmp_path):
    try:
        import cantools  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match="needs cantools"):
            frames_from_dbc(tmp_path / "x.dbc", ["M"])
    else:
        pytest.skip("cantools installed")
