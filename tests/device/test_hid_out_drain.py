"""The keyboard's OUT endpoint (LED reports) is never starved, sends or not.

f_hid queues ``qlen`` = 4 OUT requests (``hidg_set_alt``, ``hidg_alloc``); a completed one is
queued again only once the device has read it (``hidg_intout_complete`` puts it on
``completed_out_req``, ``f_hidg_intout_read`` requeues it). The emulated endpoint with
``qlen`` keeps that rule on a pseudo-terminal standing in for ``/dev/hidg0``: while four LED
reports lie unread, the host's next one is NAKed (``send_output`` returns False).
"""

import asyncio

import numpy as np
import pytest

from device.actuate import HidActionSink
from device.hid.descriptors import KEYBOARD
from device.hid.emulated import F_HID_QLEN, EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, LinkState, open_node
from device.hid.host import EmulatedHost
from device.hid.mapping import KeyChordMapping
from device.hid.reports import KeyboardLeds

LEDS = [KeyboardLeds(num_lock=bool(i & 1), caps_lock=bool(i & 2), scroll_lock=bool(i & 4))
        for i in range(12)]


@pytest.fixture
def keyboard(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host, out_reports=True,
                                qlen=F_HID_QLEN)
    yield ep, host
    ep.close()


def test_the_model_naks_the_host_once_qlen_reports_lie_unread(keyboard):
    ep, _ = keyboard
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path, read=True))
    assert writer.open()
    assert [ep.send_output(LEDS[i].to_bytes()) for i in range(F_HID_QLEN + 1)] == \
        [True] * F_HID_QLEN + [False]
    assert ep.out_naks == 1 and ep.unread_out_reports() == F_HID_QLEN
    assert writer.leds == LEDS[F_HID_QLEN - 1]  # reading hands the requests back
    assert ep.unread_out_reports() == 0 and ep.send_output(LEDS[0].to_bytes())
    writer.close()


def test_every_send_drains_the_led_reports(keyboard):
    ep, host = keyboard
    sink = HidActionSink(KeyChordMapping(), HidGadgetWriter(KEYBOARD, open_node(ep.path,
                                                                                read=True)))
    for i, leds in enumerate(LEDS):  # three times qlen, nobody asking for the LEDs
        assert ep.send_output(leds.to_bytes()), f"LED report {i} NAKed: the OUT endpoint starved"
        sink.send(np.array([i % 5, i % 2, 0]))
        ep.poll()
    assert ep.out_naks == 0 and sink.writer.stats.out_reports == len(LEDS)
    assert sink.leds == LEDS[-1]
    sink.close()


def test_a_long_run_without_sends_never_starves_the_out_endpoint(keyboard):
    ep, _ = keyboard
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path, read=True))
    sink = HidActionSink(KeyChordMapping(), writer)

    async def no_signal_for_a_while() -> list[bool]:
        sink.release_all()  # what the run loop does at its first NoSignal; then only waits
        await asyncio.sleep(0)
        accepted = []
        for leds in LEDS:
            accepted.append(ep.send_output(leds.to_bytes()))
            await asyncio.sleep(0.005)
        return accepted

    assert asyncio.run(no_signal_for_a_while()) == [True] * len(LEDS)
    assert writer.stats.out_reports == len(LEDS) and writer.leds == LEDS[-1]
    sink.close()


def test_an_unplug_stops_the_watch_and_a_replug_is_drained_again(keyboard):
    ep, _ = keyboard
    writer = HidGadgetWriter(KEYBOARD, open_node(ep.path, read=True), reopen_interval_s=0.01)
    sink = HidActionSink(KeyChordMapping(), writer)

    async def unplug_replug() -> list[bool]:
        sink.send(np.array([1, 0, 0]))
        assert ep.send_output(LEDS[1].to_bytes())
        await asyncio.sleep(0.02)
        ep.unplug()  # the pseudo-terminal's read side now says EIO: the host is gone
        for _ in range(20):
            await asyncio.sleep(0.005)
            if writer.state is LinkState.DISCONNECTED:
                break
        assert writer.state is LinkState.DISCONNECTED
        ep.plug()
        await asyncio.sleep(0.6)  # the sink reopens the node by itself, with no send
        accepted = []
        for leds in LEDS:
            accepted.append(ep.send_output(leds.to_bytes()))
            await asyncio.sleep(0.005)
        return accepted

    assert asyncio.run(unplug_replug()) == [True] * len(LEDS)
    assert writer.state is LinkState.CONNECTED and writer.leds == LEDS[-1]
    assert writer.stats.disconnects == 1 and writer.stats.reconnects == 1
    sink.close()
