"""A release's retry budget is sized from the host's polling period (bInterval and the USB
speed), and a release that still misses it is counted, kept and sent later, never left held.

The emulated node is a FIFO filled to the brim: a write gets real ``EAGAIN`` until the host
polls, as ``f_hidg_write`` returns ``-EAGAIN`` while its one IN request is pending
(``write_pending``) and ``f_hidg_req_complete`` clears it when the host has taken the report.
Here the host polls every period exactly: at full speed f_hid's ``hidg_fs_in_ep_desc`` has
bInterval 10, so every 10 ms.
"""

import asyncio
import os

import numpy as np
import pytest

from device.actuate import HidActionSink, open_sink
from device.config import load_device_config
from device.hid import timing
from device.hid.descriptors import KEYBOARD
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, SendResult, open_node
from device.hid.host import EmulatedHost, HostEvent
from device.hid.mapping import KEY_A, KEY_B, KeyChordMapping
from device.hid.reports import KeyboardReport

PRESS, RELEASE = KeyboardReport(keys=(KEY_A,)), KeyboardReport()


@pytest.mark.parametrize("speed, b_interval, period_s", [
    ("full-speed", 10, 0.010), ("low-speed", 10, 0.010), ("full-speed", 1, 0.001),
    ("high-speed", 4, 0.001), ("high-speed", 1, 125e-6), ("high-speed", 16, 4.096),
    ("super-speed", 4, 0.001), ("super-speed-plus", 4, 0.001),
])
def test_the_polling_period_from_the_speed_and_binterval(speed, b_interval, period_s):
    assert timing.poll_interval_s(speed, b_interval) == pytest.approx(period_s)


@pytest.mark.parametrize("speed, b_interval, message", [
    ("full-speed", 0, r"^bInterval = 0: out of range 1\.\.255 at full-speed$"),
    ("high-speed", 17, r"^bInterval = 17: out of range 1\.\.16 at high-speed$"),
    ("fast", 4, r"^speed = 'fast': not a USB speed \(full-speed, high-speed, "),
])
def test_a_period_that_usb_does_not_have_is_refused(speed, b_interval, message):
    with pytest.raises(ValueError, match=message):
        timing.poll_interval_s(speed, b_interval)


def _udc(tmp_path, speed, name="dummy_udc.0"):
    (tmp_path / "udc" / name).mkdir(parents=True, exist_ok=True)
    (tmp_path / "udc" / name / "current_speed").write_text(speed + "\n")
    return tmp_path / "udc"


@pytest.mark.parametrize("speed, period_s", [("high-speed", 0.001), ("full-speed", 0.010),
                                             ("UNKNOWN", 0.010)])
def test_the_gadgets_period_is_read_from_the_udcs_speed(tmp_path, speed, period_s):
    sysfs = _udc(tmp_path, speed)
    assert timing.udc_speed(sysfs=sysfs) == speed
    assert timing.gadget_poll_interval_s(sysfs=sysfs) == pytest.approx(period_s)
    assert timing.gadget_poll_interval_s("dummy_udc.0", sysfs) == pytest.approx(period_s)
    assert timing.gadget_poll_interval_s("other_udc", sysfs) is None
    assert timing.gadget_poll_interval_s(sysfs=tmp_path / "none") is None


class PollingHost:
    """A host that polls the endpoint every ``period_s`` of a clock the writer's sleeps move."""

    def __init__(self, ep, period_s, first_poll_s):
        self.ep, self.period_s, self.t, self.next = ep, period_s, 0.0, first_poll_s
        self.polling = True
        self.slept = []

    def sleep(self, s):
        self.slept.append(s)
        self.t += s
        while self.polling and self.t >= self.next - 1e-12:
            self.ep.poll()
            self.next += self.period_s


def _fill(ep):
    """Fill the FIFO with presses (the host has not polled since): the next write is EAGAIN."""
    fd = os.open(ep.path, os.O_WRONLY | os.O_NONBLOCK)
    try:
        while True:
            os.write(fd, PRESS.to_bytes())
    except BlockingIOError:
        pass
    finally:
        os.close(fd)


@pytest.fixture
def keyboard(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    yield ep, host
    ep.close()


def test_a_release_right_after_its_press_reaches_a_full_speed_host(keyboard):
    ep, host = keyboard
    fs = PollingHost(ep, 0.010, first_poll_s=0.0095)  # the worst phase: just polled
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path), sleep=fs.sleep,
                             poll_interval_s=timing.poll_interval_s("full-speed", 10))
    assert writer.send(PRESS) is SendResult.SENT
    _fill(ep)
    assert writer.send(RELEASE) is SendResult.SENT
    ep.poll()
    assert host.keys == frozenset() and writer.stats.dropped == 0
    assert sum(fs.slept) <= 2 * 0.010 + 1e-9  # two polls at most


def test_the_old_fixed_budget_drops_that_release(keyboard):
    ep, host = keyboard  # what a 3 ms budget does against a 10 ms poll: the key stays held
    fs = PollingHost(ep, 0.010, first_poll_s=0.0095)
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path), sleep=fs.sleep)
    writer.send(PRESS)
    _fill(ep)
    assert writer.send(RELEASE) is SendResult.DROPPED
    ep.poll()
    assert host.keys == {KEY_A}
    assert writer.pending_release == RELEASE  # but now it is kept ...
    assert writer.retry_pending() is SendResult.SENT  # ... and sent once the host polls
    ep.poll()
    assert host.keys == frozenset()


def test_a_dropped_release_is_counted_kept_and_sent_before_the_next_report(keyboard):
    ep, host = keyboard
    hs = PollingHost(ep, 0.001, first_poll_s=0.0)
    hs.polling = False  # the host has stopped polling
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path), sleep=hs.sleep,
                             poll_interval_s=0.001)
    writer.send(PRESS)
    _fill(ep)
    assert writer.send(RELEASE) is SendResult.DROPPED
    assert sum(hs.slept) == pytest.approx(0.002)  # two polling periods, then it gave up
    assert writer.stats.releases_dropped == 1 and writer.pending_release == RELEASE
    assert writer.retry_pending() is SendResult.DROPPED and writer.stats.releases_dropped == 1
    ep.poll()  # the host is back
    del host.events[:]
    assert writer.send(KeyboardReport(keys=(KEY_B,))) is SendResult.SENT
    ep.poll()
    assert host.events == [HostEvent("key_up", KEY_A), HostEvent("key_down", KEY_B)]
    assert writer.pending_release is None and writer.stats.releases_resent == 1


def test_the_sink_resends_a_kept_release_from_a_timer_with_no_further_action(keyboard):
    ep, host = keyboard
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path), poll_interval_s=0.001)
    sink = HidActionSink(KeyChordMapping(), writer)

    async def host_stalls_then_returns() -> None:
        sink.send(np.array([0, 1, 0]))  # A held
        ep.poll()
        assert host.keys == {KEY_A}
        _fill(ep)  # the host stops polling
        sink.send(np.array([0, 0, 0]))  # A up: dropped after 2 ms, kept
        assert writer.pending_release == RELEASE
        await asyncio.sleep(0.05)
        assert writer.pending_release == RELEASE  # tried again, still no poll
        ep.poll()  # the host polls again; the device sends nothing more on its own account
        for _ in range(100):
            await asyncio.sleep(0.005)
            ep.poll()
            if not host.keys:
                break

    asyncio.run(host_stalls_then_returns())
    assert host.keys == frozenset() and writer.pending_release is None
    assert sink.counters()["releases_dropped"] == 1 and sink.counters()["releases_resent"] == 1
    sink.close()


def test_the_hid_sink_sizes_the_budget_from_the_udcs_speed(tmp_path, keyboard, monkeypatch):
    ep, _ = keyboard
    monkeypatch.setattr(timing, "UDC_SYSFS", str(_udc(tmp_path, "full-speed")))
    (tmp_path / "d.toml").write_text(f'[actuator]\nmapping = "chord"\nnode = "{ep.path}"\n')
    sink = open_sink(load_device_config(tmp_path / "d.toml"))
    assert sink.writer.open() and sink.writer.poll_interval_s == pytest.approx(0.010)
    (tmp_path / "udc" / "dummy_udc.0" / "current_speed").write_text("high-speed\n")
    sink.writer.close()
    assert sink.writer.open() and sink.writer.poll_interval_s == pytest.approx(0.001)
    sink.close()
