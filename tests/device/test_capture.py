import asyncio
import time

import numpy as np
import pytest
from PIL import Image

from device.capture import DisplayMode, EmulatedDisplayPort, NoSignal, parse_mode
from device.capture.files import ImageFileSource


def test_display_modes_parse_and_refuse_bad_values():
    assert parse_mode("1280x720@30") == DisplayMode(1280, 720, 30.0)
    assert parse_mode("1920x1080").refresh_hz == 60.0
    with pytest.raises(ValueError, match="expected WIDTHxHEIGHT"):
        parse_mode("hd")
    with pytest.raises(ValueError, match="refresh_hz = 500"):
        DisplayMode(640, 480, 500)
    with pytest.raises(ValueError, match="pixel_format = 'YUYV'"):
        DisplayMode(640, 480, 60, "YUYV")


def window():
    return np.full((40, 60, 3), 200, np.uint8)


def test_the_host_window_is_drawn_on_the_mode_desktop():
    src = EmulatedDisplayPort(window, DisplayMode(320, 240, 60), window_at=(10, 20),
                              realtime=False)
    frame = asyncio.run(src.next_frame())
    assert frame.pixels.shape == (240, 320, 4)
    assert (frame.pixels[20:60, 10:70, :3] == 200).all() and frame.pixels[0, 0, :3].sum() == 0
    assert src.window_crop(40, 60).x == 10


def test_a_slow_consumer_sees_dropped_frames_at_the_mode_rate():
    src = EmulatedDisplayPort(window, DisplayMode(320, 240, 100), realtime=True)

    async def consume():
        first = await src.next_frame()
        time.sleep(0.055)  # the consumer is busy for about five refreshes
        return first, await src.next_frame()

    first, second = asyncio.run(consume())
    assert second.index - first.index >= 4 and src.stats.dropped >= 3


def test_hot_plug_gives_no_signal_until_plugged_again():
    src = EmulatedDisplayPort(window, DisplayMode(320, 240, 120), realtime=False)
    src.unplug()
    with pytest.raises(NoSignal, match="no signal"):
        asyncio.run(src.next_frame())
    src.plug()
    assert asyncio.run(src.next_frame()).index == 0
    assert src.stats.no_signal == 1


def test_link_drops_are_seeded():
    def run():
        src = EmulatedDisplayPort(window, DisplayMode(320, 240, 60), realtime=False,
                                  drop_probability=0.3, seed=7)
        return [asyncio.run(src.next_frame()).index for _ in range(20)], src.stats.dropped

    assert run() == run() and run()[1] > 0


def test_image_files_play_in_order_including_animation_frames(tmp_path):
    frames = [Image.new("RGB", (16, 8), (i * 40, 0, 0)) for i in range(3)]
    frames[0].save(tmp_path / "a.gif", save_all=True, append_images=frames[1:])
    Image.new("RGB", (16, 8), (0, 255, 0)).save(tmp_path / "b.png")
    src = ImageFileSource([tmp_path / "a.gif", tmp_path / "b.png"], realtime=False, loop=False)
    seen = [asyncio.run(src.next_frame()).pixels for _ in range(4)]
    assert [f.shape for f in seen] == [(8, 16, 4)] * 4 and seen[3][0, 0, 1] == 255
    with pytest.raises(NoSignal):
        asyncio.run(src.next_frame())
