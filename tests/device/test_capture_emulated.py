"""The emulated DisplayPort source: mode changes reported as V4L2 reports them, a fresh buffer
for every frame, whole repaints, and frame timing and drop counting across mode changes."""

import asyncio
import threading
import time

import numpy as np
import pytest

from device.capture.emulated import (
    SRC_CH_RESOLUTION,
    V4L2_EVENT_SOURCE_CHANGE,
    EmulatedDisplayPort,
)
from device.capture.source import DisplayMode, NoSignal


class Host:
    """A host window whose size and colour the test changes between frames."""

    def __init__(self, height=40, width=60, value=200):
        self.shape, self.value = (height, width), value

    def __call__(self):
        return np.full((*self.shape, 3), self.value, np.uint8)


def grab(src):
    return asyncio.run(src.next_frame())


def test_assigning_a_mode_gives_frames_of_the_new_size_and_one_source_change_event():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 60), realtime=False)
    assert [grab(src).index for _ in range(3)] == [0, 1, 2]
    assert src.dequeue_event() is None and src.events_pending == 0
    t = time.monotonic()
    src.mode = DisplayMode(640, 360, 30)
    assert src.mode == DisplayMode(640, 360, 30) and src.events_pending == 1
    frame = grab(src)
    assert frame.pixels.shape == (360, 640, 4) and frame.index == 0  # the clock restarted
    event = src.dequeue_event()
    assert (event.type, event.sequence, event.changes) == (V4L2_EVENT_SOURCE_CHANGE, 0,
                                                          SRC_CH_RESOLUTION)
    assert event.mode == DisplayMode(640, 360, 30) and event.timestamp >= t
    assert src.dequeue_event() is None and src.stats.source_changes == 1
    assert src.set_mode(DisplayMode(640, 360, 30)) is False  # the same mode is no change
    assert src.dequeue_event() is None and src.stats.source_changes == 1
    src.mode = "800x600@50"
    assert grab(src).pixels.shape == (600, 800, 4) and src.dequeue_event().sequence == 1


def test_changes_before_a_dequeue_merge_into_one_event_with_the_newest_mode():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 60, "RGB8"), realtime=False)
    src.mode = DisplayMode(160, 120, 60, "RGB8")
    src.mode = "100x80@30"  # a string keeps the pixel format
    assert src.events_pending == 1 and src.stats.source_changes == 2
    event = src.dequeue_event()
    assert (event.sequence, event.changes) == (1, SRC_CH_RESOLUTION)
    assert event.mode == DisplayMode(100, 80, 30, "RGB8") and src.dequeue_event() is None
    assert grab(src).pixels.shape == (80, 100, 3)
    with pytest.raises(ValueError, match="expected WIDTHxHEIGHT"):
        src.mode = "large"
    with pytest.raises(TypeError, match="mode = 1080"):
        src.mode = 1080
    assert src.mode == DisplayMode(100, 80, 30, "RGB8") and src.stats.source_changes == 2


def test_an_earlier_frame_does_not_change_when_the_next_is_captured():
    host = Host(value=10)
    src = EmulatedDisplayPort(host, DisplayMode(64, 48, 60), window_at=(4, 4), realtime=False)
    first = grab(src)
    kept = first.pixels.copy()
    host.value = 250
    second = grab(src)
    assert np.array_equal(first.pixels, kept)
    assert not np.shares_memory(first.pixels, second.pixels)
    assert second.pixels[4, 4, 0] == 250 and first.pixels[4, 4, 0] == 10
    second.pixels[:] = 7  # a consumer writing into its frame touches no later frame
    assert grab(src).pixels[0, 0].tolist() == [0, 0, 0, 255]


def black(pixels, channels=4):
    want = [0, 0, 0, 255][:channels]
    return (pixels == np.asarray(want, np.uint8)).all()


def test_a_shrinking_or_moving_window_leaves_no_stale_pixels():
    host = Host(40, 60)
    src = EmulatedDisplayPort(host, DisplayMode(128, 96, 60), window_at=(10, 20),
                              realtime=False)
    assert (grab(src).pixels[20:60, 10:70, :3] == 200).all()
    host.shape = (10, 15)
    frame = grab(src).pixels
    assert (frame[20:30, 10:25, :3] == 200).all()
    frame[20:30, 10:25] = [0, 0, 0, 255]
    assert black(frame)  # everything but the smaller window is desktop again
    src.window_at = (100, 80)
    frame = grab(src).pixels
    assert (frame[80:90, 100:115, :3] == 200).all()
    frame[80:90, 100:115] = [0, 0, 0, 255]
    assert black(frame)


def test_a_mode_change_repaints_the_whole_desktop_and_clips_the_window():
    src = EmulatedDisplayPort(Host(40, 60), DisplayMode(128, 96, 60, "RGB8"), window_at=(50, 50),
                              realtime=False)
    grab(src)
    src.mode = DisplayMode(80, 64, 60, "RGB8")
    frame = grab(src).pixels
    assert frame.shape == (64, 80, 3) and (frame[50:, 50:] == 200).all()
    frame[50:, 50:] = 0
    assert black(frame, 3)
    src.mode = DisplayMode(40, 40, 60, "RGB8")
    with pytest.raises(ValueError, match=r"window_at = \(50, 50\): outside the 40x40@60"):
        grab(src)


def test_frames_follow_the_new_refresh_rate_after_a_mode_change():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 200), realtime=True)

    async def consume(n):
        return [await src.next_frame() for _ in range(n)]

    asyncio.run(consume(3))
    t_change = time.monotonic()
    src.mode = DisplayMode(320, 240, 40)
    frames = asyncio.run(consume(4))
    indices = [f.index for f in frames]
    assert indices[0] == 0 and indices == sorted(set(indices))  # gaps only if this test lags
    for f in frames:  # frame i is due i x 25 ms after the change (at the old rate, i x 5 ms)
        assert f.t_capture >= t_change + f.index * 0.025 - 0.001
    assert frames[-1].t_capture - t_change >= 0.074


def test_a_consumer_waiting_on_the_old_clock_gets_the_new_mode_promptly_and_nothing_drops():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 2), realtime=True)

    async def scenario():
        await src.next_frame()  # frame 0 at once; frame 1 is due 500 ms later
        waiting = asyncio.ensure_future(src.next_frame())
        await asyncio.sleep(0.05)
        t = time.monotonic()
        src.mode = DisplayMode(160, 120, 10)  # its frame 0 is due at once, frame 1 in 100 ms
        return await waiting, time.monotonic() - t

    frame, waited = asyncio.run(scenario())
    assert frame.pixels.shape == (120, 160, 4) and frame.index == 0
    assert waited < 0.3 and src.stats.dropped == 0


def test_a_mode_change_from_another_thread_wakes_the_waiting_consumer():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 1), realtime=True)
    asyncio.run(src.next_frame())
    switch = threading.Timer(0.05, lambda: setattr(src, "mode", DisplayMode(64, 64, 100)))
    switch.start()
    t = time.monotonic()
    frame = asyncio.run(src.next_frame())
    switch.join()
    assert frame.pixels.shape == (64, 64, 4) and time.monotonic() - t < 0.5


def test_refreshes_missed_before_a_mode_change_are_counted_as_dropped():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 100), realtime=True)
    first = asyncio.run(src.next_frame())
    time.sleep(0.055)  # busy through refreshes 1..5 of the old mode
    src.mode = DisplayMode(320, 240, 50)
    elapsed = time.monotonic() - first.t_capture
    assert 5 <= src.stats.dropped <= int(elapsed / 0.01) + 1
    dropped = src.stats.dropped
    assert grab(src).index == 0 and src.stats.dropped == dropped


def test_unplugging_wakes_a_waiting_consumer_with_no_signal_and_plugging_restarts_the_clock():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 1), realtime=True)

    async def scenario():
        await src.next_frame()
        waiting = asyncio.ensure_future(src.next_frame())
        await asyncio.sleep(0.05)
        src.unplug()
        with pytest.raises(NoSignal, match="no signal"):
            await waiting

    t = time.monotonic()
    asyncio.run(scenario())
    # NoSignal comes one refresh (1 s) after the unplug, not after the old wait plus one
    assert time.monotonic() - t < 1.6 and src.stats.no_signal == 1
    src.plug()
    assert grab(src).index == 0 and src.stats.source_changes == 0


def test_a_mode_change_while_unplugged_applies_once_plugged():
    src = EmulatedDisplayPort(Host(), DisplayMode(320, 240, 60), realtime=False)
    src.unplug()
    src.mode = DisplayMode(160, 120, 60)
    with pytest.raises(NoSignal, match=r"160x120@60"):
        grab(src)
    src.plug()
    assert grab(src).pixels.shape == (120, 160, 4) and src.dequeue_event().mode.width == 160
