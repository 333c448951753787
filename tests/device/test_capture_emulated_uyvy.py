"""The emulated source with ``wire_format="UYVY"``: frames as a TC358743's 4:2:2 bus delivers
them, byte for byte what the V4L2 source's CPU conversion (and the GL pass) gives."""

import asyncio

import numpy as np
import pytest

from device.capture.colour import TC358743_UYVY, Encoding, decode_uyvy, rgb_to_uyvy
from device.capture.emulated import EmulatedDisplayPort
from device.capture.source import DisplayMode, TestPattern


def grab(src):
    return asyncio.run(src.next_frame())


class Noise:
    def __init__(self, height=48, width=64, seed=0):
        self.rng, self.shape = np.random.default_rng(seed), (height, width, 3)

    def __call__(self):
        return self.rng.integers(0, 256, self.shape, np.uint8)


@pytest.mark.parametrize("pixel_format", ["RGBA8", "RGB8"])
def test_uyvy_frames_are_the_bus_round_trip_of_the_rgb_frames(pixel_format):
    mode = DisplayMode(160, 120, 60, pixel_format)
    rgb = EmulatedDisplayPort(Noise(seed=1), mode, window_at=(10, 6), realtime=False)
    bus = EmulatedDisplayPort(Noise(seed=1), mode, window_at=(10, 6), realtime=False,
                              wire_format="UYVY")
    assert bus.last_uyvy is None
    for _ in range(3):
        plain, seen = grab(rgb).pixels, grab(bus).pixels
        assert seen.shape == plain.shape and seen.dtype == np.uint8
        want = decode_uyvy(rgb_to_uyvy(np.ascontiguousarray(plain[..., :3])))
        np.testing.assert_array_equal(seen[..., :3], want)
        np.testing.assert_array_equal(bus.last_uyvy, rgb_to_uyvy(
            np.ascontiguousarray(plain[..., :3]), TC358743_UYVY))
        np.testing.assert_array_equal(decode_uyvy(bus.last_uyvy), seen[..., :3])
        if pixel_format == "RGBA8":
            assert (seen[..., 3] == 255).all()
        # 4:2:2 and limited-range rounding really change random pixels
        assert not np.array_equal(seen, plain)


def test_the_black_desktop_and_greys_survive_exactly():
    grey = np.full((40, 60, 3), 77, np.uint8)
    src = EmulatedDisplayPort(lambda: grey, DisplayMode(128, 96), window_at=(4, 4),
                              realtime=False, wire_format="UYVY")
    frame = grab(src).pixels
    assert (frame[:4, :, :3] == 0).all() and (frame[4:44, 4:64, :3] == 77).all()
    # the bus carries limited range: black is Y 16, chroma 128
    assert src.last_uyvy[0, :4].tolist() == [128, 16, 128, 16]


def test_the_encoding_is_the_one_asked_for():
    bars = TestPattern(320, 240)
    enc = Encoding("bt709", full_range=True)
    src = EmulatedDisplayPort(bars, DisplayMode(320, 240), realtime=False, wire_format="UYVY",
                              encoding=enc)
    frame = grab(src).pixels
    np.testing.assert_array_equal(src.last_uyvy, rgb_to_uyvy(bars.image, enc))
    np.testing.assert_array_equal(frame[..., :3], decode_uyvy(rgb_to_uyvy(bars.image, enc), enc))
    # BT.601 limited gives different bytes for the same bars
    default = EmulatedDisplayPort(bars, DisplayMode(320, 240), realtime=False,
                                  wire_format="UYVY")
    grab(default)
    assert not np.array_equal(default.last_uyvy, src.last_uyvy)


def test_frames_are_fresh_buffers():
    src = EmulatedDisplayPort(Noise(), DisplayMode(64, 48), realtime=False, wire_format="UYVY")
    a = grab(src)
    bus_a = src.last_uyvy
    kept, kept_bus = a.pixels.copy(), bus_a.copy()
    grab(src)
    np.testing.assert_array_equal(a.pixels, kept)
    np.testing.assert_array_equal(bus_a, kept_bus)
    assert src.last_uyvy is not bus_a


def test_odd_widths_and_unknown_formats_are_refused():
    with pytest.raises(ValueError, match="even width"):
        EmulatedDisplayPort(Noise(), DisplayMode(63, 48), wire_format="UYVY")
    src = EmulatedDisplayPort(Noise(), DisplayMode(64, 48), realtime=False, wire_format="UYVY")
    with pytest.raises(ValueError, match="even width"):
        src.mode = "65x48@60"
    assert src.mode == DisplayMode(64, 48) and src.events_pending == 0
    EmulatedDisplayPort(Noise(), DisplayMode(63, 48))  # RGB frames of any width are fine
    with pytest.raises(ValueError, match="wire_format"):
        EmulatedDisplayPort(Noise(), DisplayMode(64, 48), wire_format="NV12")
