"""A tap is held long enough for a host that reads input once a frame, without blocking the
control loop: the release is scheduled on the loop, and whatever comes next sends it first."""

import asyncio
import time

import numpy as np
import pytest

from device.actuate import DEFAULT_TAP_HOLD_S, HidActionSink, open_sink, split_tap
from device.config import load_device_config
from device.hid.descriptors import KEYBOARD
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, open_node
from device.hid.host import EmulatedHost, HostEvent
from device.hid.mapping import (
    KEY_LEFT,
    KEY_RIGHT,
    AbsolutePointerMapping,
    DiscreteKeyMapping,
    KeyChordMapping,
    RelativeNudgeMapping,
)
from device.schema import ConfigError

HOLD_S = 0.05


@pytest.fixture
def rig(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    sink = HidActionSink(DiscreteKeyMapping(), HidGadgetWriter(KEYBOARD, open_node(ep.path)),
                         tap_hold_s=HOLD_S)
    yield sink, ep, host
    sink.close()
    ep.close()


def test_a_tap_is_held_for_its_hold_inside_the_loop_and_the_loop_runs_meanwhile(rig):
    sink, ep, host = rig

    async def tap() -> tuple[float, float, int]:
        t0 = time.monotonic()
        sink.send(0)
        returned = time.monotonic() - t0
        ticks = 0
        ep.poll()
        assert host.keys == {KEY_LEFT}  # the press is there at once, the release is not
        while host.keys and time.monotonic() - t0 < 1.0:
            await asyncio.sleep(0.002)
            ticks += 1
            ep.poll()
        return returned, time.monotonic() - t0, ticks

    returned, held, ticks = asyncio.run(tap())
    assert returned < 0.01  # send did not wait for the release
    assert HOLD_S <= held < HOLD_S + 0.15, held
    assert ticks >= 5  # the loop kept running while the key was held
    assert host.events == [HostEvent("key_down", KEY_LEFT), HostEvent("key_up", KEY_LEFT)]
    assert not sink.tap_pending and sink.counters() == {"SENT": 2}


def test_the_next_action_lets_a_held_tap_go_first(rig):
    sink, ep, host = rig

    async def two_taps() -> None:
        sink.send(0)
        sink.send(1)
        ep.poll()
        assert host.keys == {KEY_RIGHT}
        await asyncio.sleep(HOLD_S + 0.03)
        ep.poll()

    asyncio.run(two_taps())
    assert host.events == [HostEvent("key_down", KEY_LEFT), HostEvent("key_up", KEY_LEFT),
                           HostEvent("key_down", KEY_RIGHT), HostEvent("key_up", KEY_RIGHT)]


def test_release_all_lets_a_held_tap_go_at_once_and_nothing_follows(rig):
    sink, ep, host = rig

    async def stopped_mid_tap() -> int:
        sink.send(0)
        sink.release_all()
        ep.poll()
        assert host.keys == frozenset()
        sent = len(ep.raw)
        await asyncio.sleep(HOLD_S + 0.03)
        ep.poll()
        return len(ep.raw) - sent

    assert asyncio.run(stopped_mid_tap()) == 0  # the cancelled release was not sent later


def test_without_a_running_loop_send_holds_the_tap_itself(rig):
    sink, ep, host = rig
    t0 = time.monotonic()
    sink.send(1)
    assert time.monotonic() - t0 >= HOLD_S
    ep.poll()
    assert host.events == [HostEvent("key_down", KEY_RIGHT), HostEvent("key_up", KEY_RIGHT)]


def test_a_zero_hold_sends_the_tap_back_to_back(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    try:
        sink = HidActionSink(DiscreteKeyMapping(), HidGadgetWriter(KEYBOARD, open_node(ep.path)),
                             tap_hold_s=0)
        t0 = time.monotonic()
        sink.send(0)
        assert time.monotonic() - t0 < 0.01 and ep.poll() == 2
        sink.close()
    finally:
        ep.close()


def test_which_reports_make_a_tap():
    now, later = split_tap(AbsolutePointerMapping(button="click")(np.array([0.0, 0.0, 1.0])))
    assert [r.buttons for r in now] == [0, 1] and [r.buttons for r in later] == [0]
    now, later = split_tap(RelativeNudgeMapping()(5))
    assert [r.buttons for r in now] == [1] and [r.buttons for r in later] == [0]
    assert split_tap(DiscreteKeyMapping()(0))[1] == [DiscreteKeyMapping()(0)[1]]
    for held in (KeyChordMapping()(np.array([1, 1, 0])),
                 AbsolutePointerMapping(button="drag")(np.array([0.0, 0.0, 1.0]))):
        assert split_tap(held)[1] == []  # a held state is not a tap


def test_the_tap_hold_comes_from_the_config(tmp_path):
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, EmulatedHost())
    try:
        (tmp_path / "d.toml").write_text(f'[actuator]\nnode = "{ep.path}"\n')
        cfg = load_device_config(tmp_path / "d.toml")
        assert cfg.actuator.tap_ms == 33.3 and abs(DEFAULT_TAP_HOLD_S - 2 / 60) < 1e-12
        sink = open_sink(cfg)
        assert sink.tap_hold_s == pytest.approx(0.0333)
        sink.close()
        (tmp_path / "d.toml").write_text(f'[actuator]\nnode = "{ep.path}"\ntap_ms = 50\n')
        sink = open_sink(load_device_config(tmp_path / "d.toml"))
        assert sink.tap_hold_s == pytest.approx(0.05)
        sink.close()
    finally:
        ep.close()


@pytest.mark.parametrize("value, shown", [("5000", "5000"), ("-1", "-1"), ('"33"', "'33'"),
                                          ("nan", "nan")])
def test_a_bad_tap_ms_is_one_line_naming_the_key_the_value_and_the_limit(tmp_path, value,
                                                                         shown):
    (tmp_path / "d.toml").write_text(f"[actuator]\ntap_ms = {value}\n")
    with pytest.raises(ConfigError, match=rf"d\.toml: \[actuator\] tap_ms = {shown}: expected "
                                          r"a number 0\.\.1000$"):
        load_device_config(tmp_path / "d.toml")


def test_a_bad_hold_in_code_is_refused(tmp_path):
    writer = HidGadgetWriter(KEYBOARD, open_node(tmp_path / "none"))
    with pytest.raises(ValueError, match=r"^tap_hold_s = 2: expected a number of seconds 0\.\.1$"):
        HidActionSink(DiscreteKeyMapping(), writer, tap_hold_s=2)
