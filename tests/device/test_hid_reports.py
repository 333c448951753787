"""Report validation, round trips, action mappings and the emulated host."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from device.hid.descriptors import ABS_AXIS_MAX, ABS_MOUSE, KEYBOARD, REL_MOUSE
from device.hid.host import EmulatedHost, HostEvent
from device.hid.mapping import (
    KEY_A,
    KEY_B,
    KEY_LEFT,
    KEY_UP,
    AbsolutePointerMapping,
    KeyChordMapping,
    RelativeNudgeMapping,
)
from device.hid.reports import (
    ERROR_ROLLOVER,
    AbsMouseReport,
    KeyboardReport,
    RelMouseReport,
    decode,
)


@given(
    st.integers(0, 255),
    st.lists(st.integers(4, 0x65), max_size=6).map(tuple),
)
def test_keyboard_round_trip(mods, keys):
    r = KeyboardReport(mods, keys)
    assert decode(KEYBOARD, r.to_bytes()) == r


@given(st.integers(0, 7), st.integers(0, ABS_AXIS_MAX), st.integers(0, ABS_AXIS_MAX))
def test_abs_round_trip(b, x, y):
    r = AbsMouseReport(b, x, y)
    assert decode(ABS_MOUSE, r.to_bytes()) == r


@given(st.integers(0, 7), *[st.integers(-127, 127)] * 3)
def test_rel_round_trip(b, dx, dy, w):
    r = RelMouseReport(b, dx, dy, w)
    assert decode(REL_MOUSE, r.to_bytes()) == r


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: AbsMouseReport(x=32768), r"x=32768 out of range 0\.\.32767"),
        (lambda: AbsMouseReport(y=-1), r"y=-1 out of range"),
        (lambda: RelMouseReport(dx=128), r"dx=128 out of range -127\.\.127"),
        (lambda: RelMouseReport(buttons=8), r"buttons=8 out of range 0\.\.7"),
        (lambda: KeyboardReport(keys=(1, 2, 3, 4, 5, 6, 7)), r"keys\[0\]=1 out of range"),
        (lambda: KeyboardReport(keys=(0x66,)), r"keys\[0\]=102 out of range 4\.\.101"),
        (lambda: KeyboardReport(modifiers=1.5), r"modifiers=1.5 is not an integer"),
    ],
)
def test_bad_report_fields_are_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_error_codes_are_not_keys():
    with pytest.raises(ValueError, match=r"keys\[1\]=1 out of range 4\.\.101"):
        KeyboardReport(keys=(4, ERROR_ROLLOVER))
    assert KeyboardReport(keys=(ERROR_ROLLOVER,) * 6).is_rollover


def test_wrong_length_bytes_rejected():
    with pytest.raises(ValueError, match="keyboard report is 7 bytes, expected 8"):
        decode(KEYBOARD, bytes(7))


def test_released_keeps_abs_position():
    assert AbsMouseReport(1, 100, 200).released() == AbsMouseReport(0, 100, 200)
    assert KeyboardReport(2, (4,)).released() == KeyboardReport()


def test_relative_nudges_and_click_on_host():
    m, host = RelativeNudgeMapping(step=10), EmulatedHost(width=100, height=50, x=50, y=25)
    for a in (4, 4, 1, np.int64(3)):
        for r in m(a):
            host.receive(REL_MOUSE, r.to_bytes())
    assert (host.x, host.y) == (60, 15)
    for r in m(5):
        host.receive(REL_MOUSE, r.to_bytes())
    assert host.clicks() == 1 and host.buttons == 0
    assert host.events[-2:] == [HostEvent("button_down", 1), HostEvent("button_up", 1)]


def test_relative_motion_clamps_at_edges():
    host = EmulatedHost(width=100, height=50)
    host.apply(RelMouseReport(dx=-127, dy=-127))
    assert (host.x, host.y) == (0, 0)
    for _ in range(3):
        host.apply(RelMouseReport(dx=127, dy=127))
    assert (host.x, host.y) == (99, 49)


@pytest.mark.parametrize(
    "bad,match",
    [
        (6, r"action=6 out of range 0\.\.5"),
        (-1, "action=-1"),
        (1.0, "not an integer"),
        ([1, 2], r"shape \(2,\)"),
    ],
)
def test_relative_bad_actions(bad, match):
    with pytest.raises(ValueError, match=match):
        RelativeNudgeMapping()(bad)


@pytest.mark.parametrize(
    "low,action,px",
    [(-1.0, [-1.0, -1.0], (0, 0)), (-1.0, [1.0, 1.0], (1919, 1079)), (0.0, [0.5, 0.5], (960, 540))],
)
def test_absolute_pointing_maps_box_to_screen(low, action, px):
    (r,) = AbsolutePointerMapping(low=low)(np.array(action, dtype=np.float32))
    host = EmulatedHost()
    host.receive(ABS_MOUSE, r.to_bytes())
    assert (host.x, host.y) == px


def test_absolute_endpoints_hit_logical_limits():
    m = AbsolutePointerMapping()
    assert m([-1, 1]) == [AbsMouseReport(x=0, y=ABS_AXIS_MAX)]


@pytest.mark.parametrize(
    "bad,match",
    [
        ([1.01, 0], r"x=1.01 out of range -1.0\.\.1.0"),
        ([0, float("nan")], "y=nan"),
        ([0, 0, 0], r"shape \(3,\), expected \(2,\)"),
    ],
)
def test_absolute_bad_actions(bad, match):
    with pytest.raises(ValueError, match=match):
        AbsolutePointerMapping()(bad)


def test_key_chord_holds_and_releases_keys():
    m, host = KeyChordMapping(), EmulatedHost()
    for a in ([1, 1, 0], [1, 1, 1], [3, 0, 0], [0, 0, 0]):
        host.receive(KEYBOARD, m(np.array(a))[0].to_bytes())
        if a == [1, 1, 1]:
            assert host.keys == {KEY_UP, KEY_A, KEY_B}
    downs = [e.code for e in host.events if e.kind == "key_down"]
    assert downs == sorted([KEY_A, KEY_UP]) + [KEY_B, KEY_LEFT]
    assert host.keys == frozenset()


@pytest.mark.parametrize(
    "bad,match",
    [
        ([5, 0, 0], r"action\[0\] \(arrow\)=5 out of range 0\.\.4"),
        ([0, 2, 0], r"action\[1\] \(key_a\)=2 out of range 0\.\.1"),
        ([0, 0], r"shape \(2,\)"),
        ([0.5, 0, 0], "not integer-valued"),
    ],
)
def test_key_chord_bad_actions(bad, match):
    with pytest.raises(ValueError, match=match):
        KeyChordMapping()(bad)


def test_rollover_report_keeps_previous_keys():
    host = EmulatedHost()
    host.apply(KeyboardReport(keys=(KEY_A,)))
    host.receive(KEYBOARD, bytes([0, 0] + [ERROR_ROLLOVER] * 6))
    assert host.keys == {KEY_A}


def test_modifiers_are_keys_on_host():
    host = EmulatedHost()
    host.apply(KeyboardReport(modifiers=0x02))
    assert host.events == [HostEvent("key_down", 0xE1)]
