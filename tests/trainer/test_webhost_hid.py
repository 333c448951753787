"""The host's HID driver: reports decoded as Linux maps them, checked against a real X server."""

from __future__ import annotations

import shutil
import time

import pytest

pytest.importorskip("Xlib")
if not shutil.which("Xvfb"):
    pytest.skip("Xvfb is installed by scripts/setup.sh", allow_module_level=True)

from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE  # noqa: E402
from device.hid.emulated import EmulatedGadgetEndpoint  # noqa: E402
from device.hid.gadget import HidGadgetWriter, open_node  # noqa: E402
from device.hid.host import EmulatedHost  # noqa: E402
from device.hid.reports import (  # noqa: E402
    AbsMouseReport,
    KeyboardLeds,
    KeyboardReport,
    RelMouseReport,
)
from trainer.hosts.webhost.hid_driver import (  # noqa: E402
    REPEAT_DELAY_S,
    REPEAT_PERIOD_S,
    HostHidDriver,
    linux_keycode,
    x_keycode,
)
from trainer.hosts.webhost.keyboard_text import text_reports  # noqa: E402
from trainer.hosts.webhost.xserver import XServer  # noqa: E402

CAPS_LOCK = 0x39


def test_usages_map_to_linux_and_x_keycodes_as_the_kernel_table():
    # usage: (Linux KEY_*, X keycode)   a, z, 1, 0, Enter, Esc, Space, Up, Left, Caps Lock
    table = {0x04: 30, 0x1D: 44, 0x1E: 2, 0x27: 11, 0x28: 28, 0x29: 1, 0x2C: 57, 0x52: 103,
             0x50: 105, 0x39: 58, 0xE0: 29, 0xE1: 42, 0xE6: 100, 0xE7: 126}
    for usage, linux in table.items():
        assert linux_keycode(usage) == linux and x_keycode(usage) == linux + 8
    assert linux_keycode(0x00) is None and linux_keycode(0x03) is None  # error codes


def test_the_keyboard_endpoint_carries_the_led_out_report_back_to_the_device(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host, out_reports=True)
    try:
        writer = HidGadgetWriter(KEYBOARD, open_node(ep.path, read=True))
        writer.send(KeyboardReport(keys=(0x04,)))
        assert ep.poll() == 1 and host.keys == {0x04}
        ep.send_output(KeyboardLeds(caps_lock=True).to_bytes())
        time.sleep(0.05)
        assert writer.leds == KeyboardLeds(caps_lock=True)
        with pytest.raises(ValueError, match="OUT report is 2 bytes, expected 1"):
            ep.send_output(b"\0\0")
        writer.close()
    finally:
        ep.close()
    assert not ep.path.exists()


@pytest.fixture(scope="module")
def x():
    with XServer("1280x720") as server, HostHidDriver(server.display) as driver:
        writers = {f.name: HidGadgetWriter(f, open_node(driver.path(f), read=True))
                   for f in (KEYBOARD, ABS_MOUSE, REL_MOUSE)}
        yield driver, writers
        for w in writers.values():
            w.close()


def _send(x, *reports):
    driver, writers = x
    want = driver.delivered + len(reports)  # everything sent before has been delivered
    for r in reports:
        writers[r.function.name].send(r)
    driver.wait_delivered(want)
    return driver.dpy.screen().root.query_pointer()


def test_absolute_axis_is_scaled_onto_the_screen_and_relative_motion_clamps(x):
    for (ax, ay), (px, py) in {(0, 0): (0, 0), (32767, 32767): (1279, 719),
                               (16384, 8192): (640, 180)}.items():
        p = _send(x, AbsMouseReport(x=ax, y=ay))
        assert (p.root_x, p.root_y) == (px, py) == (round(ax * 1279 / 32767),
                                                    round(ay * 719 / 32767))
    p = _send(x, AbsMouseReport(x=0, y=0), RelMouseReport(dx=5, dy=-3))
    assert (p.root_x, p.root_y) == (5, 0)  # clamped at the top edge
    p = _send(x, RelMouseReport(dx=127, dy=100), RelMouseReport(dx=-2, dy=1))
    assert (p.root_x, p.root_y) == (130, 101)


def test_buttons_press_and_release_in_x(x):
    from Xlib import X

    p = _send(x, RelMouseReport(buttons=1))
    assert p.mask & X.Button1Mask
    p = _send(x, RelMouseReport(buttons=2))  # HID button 2 is the right button: X's 3
    assert p.mask & X.Button3Mask and not p.mask & X.Button1Mask
    p = _send(x, RelMouseReport())
    assert not p.mask & (X.Button1Mask | X.Button2Mask | X.Button3Mask)


def test_caps_lock_goes_to_x_and_its_led_comes_back(x):
    from Xlib import X

    driver, writers = x
    p = _send(x, KeyboardReport(keys=(CAPS_LOCK,)), KeyboardReport())
    time.sleep(0.05)
    assert p.mask & X.LockMask and writers["keyboard"].leds == KeyboardLeds(caps_lock=True)
    p = _send(x, KeyboardReport(keys=(CAPS_LOCK,)), KeyboardReport())
    time.sleep(0.05)
    assert not p.mask & X.LockMask and writers["keyboard"].leds == KeyboardLeds()


def test_a_held_key_repeats_with_the_kernel_delay_and_period(x):
    watcher = _watch(x[0].display)
    _send(x, *text_reports("q"))  # a tap: one press
    assert watcher() == 1
    watcher = _watch(x[0].display)
    _send(x, KeyboardReport(keys=(0x14,)))  # q held past the delay, for ten periods
    time.sleep(REPEAT_DELAY_S + 10 * REPEAT_PERIOD_S)
    _send(x, KeyboardReport())
    assert 6 <= watcher() <= 14  # 1 + about 10 repeats, on a loaded machine
    watcher = _watch(x[0].display)
    _send(x, KeyboardReport(modifiers=0x02))  # Left Shift held: modifiers do not repeat
    time.sleep(REPEAT_DELAY_S + 5 * REPEAT_PERIOD_S)
    _send(x, KeyboardReport())
    assert watcher(x_keycode(0xE1)) == 1


def _watch(display: str):
    """A focused window; the returned function counts KeyPress events of one key (q)."""
    from Xlib import X
    from Xlib import display as xdisplay

    dpy = xdisplay.Display(display)
    screen = dpy.screen()
    win = screen.root.create_window(0, 0, 100, 100, 0, screen.root_depth,
                                    event_mask=X.KeyPressMask | X.KeyReleaseMask)
    win.map()
    dpy.sync()
    win.set_input_focus(X.RevertToPointerRoot, X.CurrentTime)
    dpy.sync()

    def presses(keycode: int = x_keycode(0x14)) -> int:
        time.sleep(0.05)
        n = 0
        while dpy.pending_events():
            ev = dpy.next_event()
            n += ev.type == X.KeyPress and ev.detail == keycode
        win.destroy()
        dpy.close()
        return n

    return presses
