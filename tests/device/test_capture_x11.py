"""The ``x11`` capture source on a real Xvfb: a known pixel through the plug-in registry, frame
indices and drops counted as the emulated source counts them, NoSignal when the display goes
away, a reconnect at a new size reported as a source change, and `device run` on it."""

import asyncio
import json
import sys
import time

import numpy as np
import pytest

from device.capture import NoSignal, open_source
from device.capture.source import DisplayMode
from device.capture.timing import SRC_CH_RESOLUTION, V4L2_EVENT_SOURCE_CHANGE
from device.capture.xdisplay import XDisplaySource, bgrx_to_rgba
from device.command_line import main
from device.config import DeviceConfig
from tests.device.run_support import ServerThread, emulated_device_toml
from trainer.hosts.webhost.xserver import XServer

COLOUR = (30, 60, 90)
PATCH = (200, 40, 220, 255)


def paint(display: str, width: int, height: int) -> None:
    """Root background COLOUR with a PATCH square at (16..48, 8..40), drawn by an X client
    that then disconnects (the server runs with -noreset, so the drawing stays)."""
    from Xlib import display as xdisplay

    d = xdisplay.Display(display)
    try:
        root = d.screen().root
        root.change_attributes(background_pixel=(COLOUR[0] << 16) | (COLOUR[1] << 8) | COLOUR[2])
        root.clear_area(0, 0, width, height)
        gc = root.create_gc(foreground=(PATCH[0] << 16) | (PATCH[1] << 8) | PATCH[2])
        root.fill_rectangle(gc, 16, 8, 32, 32)
        d.sync()
    finally:
        d.close()


@pytest.fixture
def xvfb():
    with XServer("200x160x24") as x:
        paint(x.display, 200, 160)
        yield x


def grab(src):
    return asyncio.run(src.next_frame())


def section(display: str, fps: float = 50.0):
    capture = DeviceConfig().capture
    capture.type, capture.display, capture.fps = "x11", display, fps
    return capture


def test_the_registry_opens_x11_and_a_frame_has_the_painted_pixels(xvfb):
    src = open_source(section(xvfb.display))
    try:
        assert isinstance(src, XDisplaySource) and src.mode == DisplayMode(200, 160, 50.0)
        frame = grab(src)
        assert frame.pixels.shape == (160, 200, 4) and frame.pixels.dtype == np.uint8
        assert tuple(frame.pixels[100, 100]) == (*COLOUR, 255)
        assert tuple(frame.pixels[20, 30]) == PATCH
        assert tuple(frame.pixels[20, 50]) == (*COLOUR, 255)  # just right of the patch
        again = grab(src)
        assert not np.shares_memory(frame.pixels, again.pixels)  # a fresh buffer each frame
        screen = src._screen
        assert screen.shared_memory and screen._direct_worked  # from the XShm segment
        screen._direct = False  # mss's own grab (the fallback) reads the same pixels
        np.testing.assert_array_equal(grab(src).pixels, frame.pixels)
    finally:
        src.close()


def test_frames_come_at_refresh_times_and_skipped_refreshes_count_as_dropped(xvfb):
    src = XDisplaySource(xvfb.display, fps=50.0)
    try:
        frames = [grab(src) for _ in range(5)]
        assert [f.index for f in frames] == [0, 1, 2, 3, 4]
        times = [f.t_capture for f in frames]
        assert times == sorted(set(times))  # strictly increasing
        assert times[-1] - times[0] >= 4 * 0.02 * 0.9  # paced at 50 Hz, not as fast as it can
        assert src.stats.frames == 5 and src.stats.dropped == 0
        time.sleep(0.2)  # ten refreshes go by unread
        late = grab(src)
        assert late.index >= 5 + 8
        assert src.stats.dropped == late.index - 5  # every skipped refresh, exactly
        assert grab(src).index == late.index + 1 and src.stats.frames == 7
    finally:
        src.close()


def test_a_display_that_goes_away_is_no_signal_and_one_that_returns_resized_a_change():
    x = XServer("200x160x24").start()
    try:
        paint(x.display, 200, 160)
        src = XDisplaySource(x.display, fps=100.0, backoff=(0.05, 0.2))
        try:
            assert grab(src).pixels.shape == (160, 200, 4)
            display = x.display
            x.stop()
            with pytest.raises(NoSignal, match=rf"X display {display}: the X server went away"):
                grab(src)
            assert not src.is_open and src.stats.errors == 1
            t0 = time.monotonic()
            with pytest.raises(NoSignal, match=r"cannot connect .*; next try in 0\.10 s"):
                grab(src)
            assert time.monotonic() - t0 >= 0.04  # the read waited out the backoff
            assert src.stats.failed_reopens == 1 and src.stats.no_signal == 2
            x = XServer("320x180x24", display).start()  # the host is back, at another mode
            frame = None
            for _ in range(10):
                try:
                    frame = grab(src)
                    break
                except NoSignal:
                    pass
            assert frame is not None and frame.pixels.shape == (180, 320, 4)
            assert frame.index == 0 and src.mode == DisplayMode(320, 180, 100.0)
            event = src.dequeue_event()
            assert (event.type, event.changes) == (V4L2_EVENT_SOURCE_CHANGE, SRC_CH_RESOLUTION)
            assert event.mode == src.mode and src.dequeue_event() is None
            assert src.stats.reopens == 1 and src.stats.source_changes == 1
            assert src.stats.dropped == 0  # the time without a display is no signal, not drops
        finally:
            src.close()
    finally:
        x.stop()


def test_no_display_and_no_mss_are_one_clear_line(monkeypatch):
    with XServer("160x160x24") as x:
        gone = x.display
    with pytest.raises(RuntimeError, match=rf"X display {gone}: cannot grab \(cannot connect"):
        XDisplaySource(gone)
    with pytest.raises(ValueError, match=r"\[capture\] fps = 500: the x11 source grabs at "
                                         r"1\.\.240"):
        XDisplaySource(gone, fps=500)
    monkeypatch.setitem(sys.modules, "mss", None)
    with pytest.raises(RuntimeError, match="the x11 source needs mss: pip install mss"):
        XDisplaySource(gone)


def test_bgrx_to_rgba_swaps_red_and_blue_and_makes_alpha_opaque():
    bgrx = np.array([[[1, 2, 3, 0], [4, 5, 6, 7]]], np.uint8)
    np.testing.assert_array_equal(bgrx_to_rgba(bgrx.tobytes(), 2, 1),
                                  [[[3, 2, 1, 255], [6, 5, 4, 255]]])


def test_device_run_makes_decisions_on_frames_of_an_x_display(xvfb, tmp_path, capsys):
    server = ServerThread()
    try:
        config = emulated_device_toml(
            tmp_path, server.port, '[actuator]\ntype = "log"\n',
            capture=f'type = "x11"\ndisplay = "{xvfb.display}"\nfps = 60')
        assert main(["device", "run", "--config", str(config), "--decisions", "3"]) == 0
    finally:
        server.stop()
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["actions"] == 3
    assert server.shapes == [(160, 200, 4)] * 3  # whole RGBA frames of the display
