"""The gadget writer against an emulated /dev/hidgN: a real FIFO, real EAGAIN and EPIPE."""

import errno
import os
import time

import pytest

from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.gadget import HidGadgetWriter, LinkState, SendResult, open_node
from device.hid.host import EmulatedHost
from device.hid.reports import AbsMouseReport, KeyboardReport, RelMouseReport


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


@pytest.fixture
def rig(tmp_path):
    host = EmulatedHost(width=100, height=100)
    endpoints = []
    states = []
    clock = FakeClock()

    def make(function, **kw):
        ep = EmulatedGadgetEndpoint(tmp_path / f"hidg{len(endpoints)}", function, host)
        endpoints.append(ep)
        w = HidGadgetWriter(
            function, open_node(ep.path), on_state_change=states.append, clock=clock, **kw
        )
        return ep, w

    yield make, host, states, clock
    for ep in endpoints:
        ep.close()


def test_reports_reach_host_in_order(rig):
    make, host, states, _ = rig
    ep, w = make(KEYBOARD)
    assert w.open() and states == [LinkState.CONNECTED]
    assert w.send(KeyboardReport(keys=(4,))) is SendResult.SENT
    assert w.send(KeyboardReport(keys=(4, 5))) is SendResult.SENT
    assert ep.poll() == 2
    assert ep.raw == [bytes([0, 0, 4, 0, 0, 0, 0, 0]), bytes([0, 0, 4, 5, 0, 0, 0, 0])]
    assert host.keys == {4, 5}


def test_host_not_polling_drops_after_bounded_retries(rig):
    make, host, _, _ = rig
    sleeps = []
    ep, w = make(REL_MOUSE, retries=3, backoff_s=0.001, sleep=sleeps.append)
    w.open()
    sent = 0
    while w.send(RelMouseReport(dx=1)) is SendResult.SENT:
        sent += 1
        assert sent < 10_000
    # A one-page pipe holds exactly 4096 / 4 reports, then the kernel says EAGAIN.
    assert sent == 4096 // REL_MOUSE.report_length
    assert w.stats.dropped == 1 and w.stats.retries == 3
    assert sleeps == [0.001, 0.002, 0.003]
    assert w.state is LinkState.CONNECTED
    # The host polls again and drains the endpoint: writes go through again.
    assert ep.poll() == sent
    assert w.send(RelMouseReport(dx=-1)) is SendResult.SENT
    assert ep.poll() == 1
    assert host.x == 98  # clamped at the right edge (99) by the first 1024 nudges, then -1


def test_full_pipe_never_blocks_with_real_sleep(rig):
    make, _, _, _ = rig
    _, w = make(KEYBOARD, retries=2, backoff_s=0.001)
    w.open()
    while w.send(KeyboardReport()) is SendResult.SENT:
        pass
    t0 = time.monotonic()
    assert w.send(KeyboardReport()) is SendResult.DROPPED
    assert time.monotonic() - t0 < 0.1


def test_unplug_is_a_visible_state_change_and_reopen_reconnects(rig):
    make, host, states, clock = rig
    ep, w = make(KEYBOARD, reopen_interval_s=0.5)
    w.open()
    w.send(KeyboardReport(keys=(4,)))
    ep.poll()
    ep.unplug()
    assert host.keys == frozenset()  # the host released everything on disconnect
    assert w.send(KeyboardReport(keys=(5,))) is SendResult.DISCONNECTED  # real EPIPE
    assert w.state is LinkState.DISCONNECTED
    assert states == [LinkState.CONNECTED, LinkState.DISCONNECTED]
    assert w.stats.disconnects == 1
    ep.plug()
    assert w.send(KeyboardReport(keys=(5,))) is SendResult.DISCONNECTED  # within interval
    clock.t = 1.0
    assert w.send(KeyboardReport(keys=(5,))) is SendResult.SENT
    assert w.stats.reconnects == 1 and states[-1] is LinkState.CONNECTED
    ep.poll()
    assert host.keys == {5}


def test_open_while_unplugged_reports_not_connected(rig):
    make, _, states, _ = rig
    ep, w = make(KEYBOARD)
    ep.unplug()
    assert not w.open()  # FIFO without a reader: ENXIO, like a node with no host
    assert w.state is LinkState.DISCONNECTED and states == []


def test_close_sends_release_all(rig):
    make, host, states, _ = rig
    kb, wk = make(KEYBOARD)
    ab, wa = make(ABS_MOUSE)
    with wk, wa:
        wk.send(KeyboardReport(modifiers=1, keys=(4,)))
        wa.send(AbsMouseReport(buttons=1, x=16384, y=16384))
        kb.poll()
        ab.poll()
        assert host.keys == {4} and host.buttons == 1
    kb.poll()
    ab.poll()
    assert host.keys == frozenset() and host.modifiers == 0 and host.buttons == 0
    assert (host.x, host.y) == (50, 50)  # released in place, no warp to the corner
    assert ab.raw[-1] == AbsMouseReport(x=16384, y=16384).to_bytes()
    assert states[-1] is LinkState.DISCONNECTED


def test_close_with_nothing_sent_writes_nothing(rig):
    make, _, _, _ = rig
    ep, w = make(ABS_MOUSE)
    w.open()
    w.close()
    assert ep.poll() == 0


def test_report_for_other_function_rejected(rig):
    make, _, _, _ = rig
    _, w = make(KEYBOARD)
    with pytest.raises(ValueError, match="'rel-mouse' sent to the 'keyboard' writer"):
        w.send(RelMouseReport())


def test_eshutdown_from_node_is_unplug():
    def failing_write_fd():
        r, wfd = os.pipe()
        os.close(r)
        return wfd

    w = HidGadgetWriter(KEYBOARD, failing_write_fd)
    w.open()
    assert w.send(KeyboardReport()) is SendResult.DISCONNECTED
    assert w.stats.disconnects == 1


def test_unexpected_open_error_propagates(tmp_path):
    def opener():
        raise PermissionError(errno.EACCES, "Permission denied")

    with pytest.raises(PermissionError):
        HidGadgetWriter(KEYBOARD, opener).open()
