"""The V4L2 source without a kernel device: buffers with padded lines, the frame rate from DV
timings and G_PARM, and reopening with backoff after driver errors, on a scripted node."""

import asyncio
import errno
import logging
import time
from types import SimpleNamespace

import numpy as np
import pytest

from device.capture.source import DisplayMode, NoSignal
from device.capture.v4l2 import (
    BufferFormat,
    V4L2Source,
    dv_timings_hz,
    frame_pixels,
    time_per_frame_hz,
)


def padded_buffer(pixels, bytes_per_line, pad=0xEE):
    """A driver's buffer: each RGB line followed by padding bytes up to the stride."""
    h, w, _ = pixels.shape
    buf = np.full((h, bytes_per_line), pad, np.uint8)
    buf[:, :w * 3] = pixels.reshape(h, w * 3)
    return buf.tobytes()


def test_padded_lines_are_cut_out_and_the_frame_is_a_copy():
    pixels = np.arange(3 * 5 * 3, dtype=np.uint8).reshape(3, 5, 3)
    data = bytearray(padded_buffer(pixels, 20))  # 15 bytes of pixels + 5 of padding a line
    out = frame_pixels(data, BufferFormat(5, 3, 20))
    assert out.shape == (3, 5, 3) and np.array_equal(out, pixels)
    assert out.flags.c_contiguous and out.flags.writeable
    data[:] = bytes(len(data))  # the driver refills the buffer
    assert np.array_equal(out, pixels)
    bgr = frame_pixels(padded_buffer(pixels[..., ::-1], 32), BufferFormat(5, 3, 32, "BGR24"))
    assert np.array_equal(bgr, pixels)
    unpadded_last = padded_buffer(pixels, 20)[:-5]  # the last line need not be padded
    assert np.array_equal(frame_pixels(unpadded_last, BufferFormat(5, 3, 20)), pixels)


def test_bad_formats_and_short_buffers_are_named():
    with pytest.raises(ValueError, match=r"bytes_per_line = 14: less than one 5-pixel line "
                                         r"of 3 bytes \(15\)"):
        BufferFormat(5, 3, 14)
    with pytest.raises(ValueError, match="pixel format 'UYVY' is not read here"):
        BufferFormat(5, 3, 20, "UYVY")
    with pytest.raises(ValueError, match="buffer of 50 bytes: a 5x3 frame at 20 bytes per line "
                                         "needs 55"):
        frame_pixels(bytes(50), BufferFormat(5, 3, 20))


def bt(width, hfp, hsync, hbp, height, vfp, vsync, vbp, pixelclock, interlaced=0, il=(0, 0, 0),
       flags=0):
    return SimpleNamespace(width=width, hfrontporch=hfp, hsync=hsync, hbackporch=hbp,
                           height=height, vfrontporch=vfp, vsync=vsync, vbackporch=vbp,
                           interlaced=interlaced, il_vfrontporch=il[0], il_vsync=il[1],
                           il_vbackporch=il[2], pixelclock=pixelclock, flags=flags)


def test_frame_rate_from_dv_timings_and_time_per_frame():
    cea_1080p60 = bt(1920, 88, 44, 148, 1080, 4, 5, 36, 148_500_000)
    assert dv_timings_hz(cea_1080p60) == pytest.approx(60.0)
    cea_720p60_reduced = bt(1280, 110, 40, 220, 720, 5, 5, 20, 74_250_000, flags=0b110)
    assert dv_timings_hz(cea_720p60_reduced) == pytest.approx(59.94, abs=0.001)
    cea_1080i60 = bt(1920, 88, 44, 148, 1080, 2, 5, 15, 74_250_000, 1, (2, 5, 16))
    assert dv_timings_hz(cea_1080i60) == pytest.approx(30.0)  # frames, two fields each
    assert dv_timings_hz(bt(0, 0, 0, 0, 0, 0, 0, 0, 0)) is None  # no signal: zeroed timings
    assert time_per_frame_hz(1001, 30000) == pytest.approx(29.97, abs=0.001)
    assert time_per_frame_hz(0, 0) is None


class FakeNode:
    """A capture node that plays a script: (data, sequence) pairs, or exceptions to raise."""

    def __init__(self, fmt, script=(), rate=60.0):
        self.fmt, self.script, self.rate = fmt, list(script), rate
        self.closed = 0
        self.asked = None

    def configure(self, mode):
        self.asked = mode
        if isinstance(self.fmt, Exception):
            raise self.fmt
        return self.fmt

    def frame_rate(self):
        return self.rate

    def read(self):
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        return item

    def close(self):
        self.closed += 1


class Opener:
    """Hands out scripted nodes (or raises) and notes when each open was tried."""

    def __init__(self, *nodes):
        self.nodes = list(nodes)
        self.tries = []

    def __call__(self, path):
        self.tries.append(time.monotonic())
        node = self.nodes.pop(0)
        if isinstance(node, Exception):
            raise node
        return node


FMT = BufferFormat(4, 2, 16)


def frame(seq, value=10, fmt=FMT):
    pixels = np.full((fmt.height, fmt.width, 3), value, np.uint8)
    return padded_buffer(pixels, fmt.bytes_per_line), seq


def grab(src):
    return asyncio.run(src.next_frame())


def test_the_mode_takes_the_driver_size_and_rate(caplog):
    node = FakeNode(BufferFormat(640, 480, 1920), rate=50.0)
    src = V4L2Source("/dev/video9", DisplayMode(640, 480, 30), opener=Opener(node))
    assert src.mode == DisplayMode(640, 480, 50.0, "RGB8") and node.asked.refresh_hz == 30
    src = V4L2Source("/dev/video9", DisplayMode(640, 480, 30),
                     opener=Opener(FakeNode(BufferFormat(640, 480, 1920), rate=None)))
    assert src.mode.refresh_hz == 30  # the driver says nothing: the configured rate
    with caplog.at_level(logging.WARNING):
        src = V4L2Source("/dev/video9", opener=Opener(FakeNode(FMT, rate=None)))
    assert src.mode.refresh_hz == 60 and "reports no usable frame rate" in caplog.text


def test_a_driver_error_closes_then_reopens_after_the_backoff():
    first = FakeNode(FMT, [frame(0), OSError(errno.EIO, "VIDIOC_DQBUF: Input/output error")])
    second = FakeNode(BufferFormat(8, 6, 32), [frame(0, 99, BufferFormat(8, 6, 32))], rate=30)
    opener = Opener(first, second)
    src = V4L2Source("/dev/video9", opener=opener, backoff=(0.05, 1.0))
    assert grab(src).pixels.shape == (2, 4, 3)
    with pytest.raises(NoSignal, match=r"Input/output error; reopening in 0.05 s"):
        grab(src)
    assert first.closed == 1 and not src.is_open and src.stats.errors == 1
    out = grab(src)  # waits out the backoff, reopens, reads the new node
    assert opener.tries[1] - opener.tries[0] >= 0.05
    assert out.pixels.shape == (6, 8, 3) and (out.pixels == 99).all() and out.index == 1
    assert src.mode == DisplayMode(8, 6, 30, "RGB8") and src.stats.reopens == 1


def test_failed_reopens_back_off_doubling_to_the_cap_and_a_good_frame_resets_it():
    gone = OSError(errno.ENODEV, "No such device")
    nodes = [FakeNode(FMT, [OSError(errno.EIO, "EIO")])]
    nodes += [FileNotFoundError(2, "No such file or directory")] * 4
    nodes += [FakeNode(FMT, [frame(0), gone]), FakeNode(FMT, [frame(0)])]
    opener = Opener(*nodes)
    src = V4L2Source("/dev/video9", opener=opener, backoff=(0.02, 0.08))
    with pytest.raises(NoSignal, match="EIO; reopening in 0.02 s"):
        grab(src)
    for wait in ("0.04", "0.08", "0.08", "0.08"):  # doubling, then capped
        with pytest.raises(NoSignal, match=f"reopen failed .*; next try in {wait} s"):
            grab(src)
    assert src.stats.failed_reopens == 4
    assert grab(src).index == 0 and src.stats.reopens == 1  # the fifth reopen works
    gaps = np.diff(opener.tries)
    assert (gaps >= [0.02, 0.04, 0.08, 0.08, 0.08]).all()  # each try waited its delay out
    with pytest.raises(NoSignal, match="No such device; reopening in 0.02 s"):
        grab(src)  # the good frame reset the delay to its first value
    grab(src)
    assert src.stats.reopens == 2 and src.stats.errors == 2


def test_sequence_gaps_count_as_dropped_and_a_short_buffer_loses_one_frame():
    node = FakeNode(FMT, [frame(0), frame(1), frame(4), (b"\x00" * 7, 5), frame(6)])
    src = V4L2Source("/dev/video9", opener=Opener(node))
    assert [grab(src).index for _ in range(3)] == [0, 1, 2]
    assert src.stats.dropped == 2
    with pytest.raises(NoSignal, match="buffer of 7 bytes"):
        grab(src)
    assert src.stats.dropped == 3 and src.is_open and node.closed == 0
    grab(src)
    assert src.stats.dropped == 3 and src.stats.frames == 4


def test_the_first_open_error_is_raised_and_a_bad_format_closes_the_node():
    with pytest.raises(FileNotFoundError):
        V4L2Source("/dev/video9", opener=Opener(FileNotFoundError(2, "no /dev/video9")))
    node = FakeNode(ValueError("pixel format 'UYVY' is not read here"))
    with pytest.raises(ValueError, match="UYVY"):
        V4L2Source("/dev/video9", opener=Opener(node))
    assert node.closed == 1
    with pytest.raises(ValueError, match=r"backoff = \(1.0, 0.5\)"):
        V4L2Source("/dev/video9", opener=Opener(FakeNode(FMT)), backoff=(1.0, 0.5))
    node = FakeNode(FMT)
    src = V4L2Source("/dev/video9", opener=Opener(node))
    src.close()
    src.close()
    assert node.closed == 1 and not src.is_open
