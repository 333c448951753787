"""The V4L2 source without a kernel device: buffers with padded lines, the frame rate from DV
timings and G_PARM, reopening with backoff after driver errors, the EDID, DV timings set on open
and source-change events followed, on a scripted node."""

import asyncio
import errno
import logging
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest

from device.capture.edid import Timing, build_edid
from device.capture.source import DisplayMode, NoSignal
from device.capture.timing import SRC_CH_RESOLUTION
from device.capture.v4l2 import (
    BufferFormat,
    FrameRead,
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
    with pytest.raises(ValueError, match="pixel format 'YUYV' is not read here"):
        BufferFormat(5, 3, 20, "YUYV")
    with pytest.raises(ValueError, match="5x3 UYVY: the width must be even"):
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
    """A capture node that plays a script: (data, sequence) pairs, or exceptions to raise.

    ``timings`` is what VIDIOC_QUERY_DV_TIMINGS answers, in turn (a Timing, or an OSError;
    the last one repeats; None: a node without DV timings, ENOTTY); ``events`` holds the
    `changes` bits of source-change events pending before each read (by read number), and
    ``formats`` the format each S_FMT size settles on (default: the asked size, unpadded)."""

    def __init__(self, fmt, script=(), rate=60.0, timings=None, events=None, edid_errno=None):
        self.fmt, self.script, self.rate = fmt, list(script), rate
        self.timings = list(timings) if timings is not None else None
        self.events = dict(events or {})
        self.edid_errno = edid_errno
        self.closed = 0
        self.reads = 0
        self.asked = None
        self.calls: list = []

    def open(self):
        self.calls.append("open")

    def set_edid(self, edid):
        self.edid = edid
        self.calls.append(("S_EDID", len(edid)))
        if self.edid_errno is not None:
            raise OSError(self.edid_errno, os.strerror(self.edid_errno))

    def query_dv_timings(self):
        self.calls.append("QUERY_DV_TIMINGS")
        if self.timings is None:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")
        t = self.timings.pop(0) if len(self.timings) > 1 else self.timings[0]
        if isinstance(t, Exception):
            raise t
        return t

    def set_dv_timings(self, timings):
        self.calls.append(("S_DV_TIMINGS", timings.width, timings.height))

    def subscribe_source_change(self):
        if self.timings is None:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")
        self.calls.append("SUBSCRIBE_EVENT")

    def dequeue_event(self):
        return self.events.pop(self.reads, None)

    def stop(self):
        self.calls.append("stop")

    def configure(self, mode):
        self.asked = mode
        self.calls.append(("configure", mode and (mode.width, mode.height)))
        if isinstance(self.fmt, Exception):
            raise self.fmt
        if self.timings is not None:
            return BufferFormat(mode.width, mode.height, mode.width * 3)
        return self.fmt

    def frame_rate(self):
        return self.rate

    def read(self, timeout_s, convert):
        """One scripted item: (data, sequence), an exception, or None (a wait that timed
        out: the read sleeps `timeout_s`, as the real select would)."""
        self.reads += 1
        item = self.script.pop(0)
        if isinstance(item, Exception):
            raise item
        if item is None:
            time.sleep(timeout_s)
            return None
        data, sequence = item
        return FrameRead(convert(memoryview(data), len(data)), sequence)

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


def small_timing(width, height, hz=60):
    """Timings of a tiny mode (blanking of 6 pixels and 3 lines) at ``hz``."""
    return Timing(width, 2, 2, 2, height, 1, 1, 1, (width + 6) * (height + 3) * hz)


T8X6, T12X4 = small_timing(8, 6), small_timing(12, 4, 50)


def fmt_of(t):
    return BufferFormat(t.width, t.height, t.width * 3)


def test_open_loads_the_edid_then_sets_the_queried_timings_and_sizes_the_buffers(caplog):
    node = FakeNode(FMT, [frame(0, 7, fmt_of(T8X6))], rate=dv_timings_hz(T8X6), timings=[T8X6])
    with caplog.at_level(logging.WARNING):
        src = V4L2Source("/dev/video9", DisplayMode(4, 2, 30), opener=Opener(node))
    assert node.calls == ["open", ("S_EDID", 128), "QUERY_DV_TIMINGS", ("S_DV_TIMINGS", 8, 6),
                          "SUBSCRIBE_EVENT", ("configure", (8, 6))]
    assert node.edid == build_edid()  # the modes the device encodes
    assert src.timings is T8X6 and src.mode == DisplayMode(8, 6, 60, "RGB8")
    assert "the host sends 8x6, not the configured 4x2@30" in caplog.text
    assert grab(src).pixels.shape == (6, 8, 3)


def test_no_signal_at_boot_is_retried_and_the_edid_is_loaded_only_once():
    dark = FakeNode(FMT, timings=[OSError(errno.ENOLINK, "Link has been severed")])
    zero = FakeNode(FMT, timings=[small_timing(8, 6, 0)])  # a receiver without lock: zeroes
    lit = FakeNode(FMT, [frame(0, 5, fmt_of(T8X6))], timings=[T8X6])
    opener = Opener(dark, zero, lit)
    src = V4L2Source("/dev/video9", opener=opener, backoff=(0.02, 0.1))  # does not raise
    assert not src.is_open and dark.closed == 1 and src.stats.no_signal == 1
    with pytest.raises(NoSignal, match=r"no signal \(zero timings\); next try in 0.04 s"):
        grab(src)
    out = grab(src)
    assert out.pixels.shape == (6, 8, 3) and (out.pixels == 5).all()
    assert src.stats.no_signal == 2 and src.stats.reopens == 1
    assert [c for n in (dark, zero, lit) for c in n.calls if c[0] == "S_EDID"] == [
        ("S_EDID", 128)]  # a second load would make the host re-detect the display


def test_a_source_change_requeries_the_timings_and_frames_take_the_new_size():
    script = [frame(0, 1, fmt_of(T8X6)), frame(1, 2, fmt_of(T8X6)), frame(2, 3, fmt_of(T12X4))]
    node = FakeNode(FMT, script, rate=60, timings=[T8X6, T12X4],
                    events={2: SRC_CH_RESOLUTION})
    src = V4L2Source("/dev/video9", opener=Opener(node))
    assert [grab(src).pixels.shape for _ in range(3)] == [(6, 8, 3), (6, 8, 3), (4, 12, 3)]
    assert src.mode.width == 12 and src.mode.height == 4 and src.timings is T12X4
    assert src.stats.source_changes == 1 and src.stats.reopens == 0 and node.closed == 0
    after = node.calls[node.calls.index(("configure", (8, 6))) + 1:]
    assert after == ["stop", "QUERY_DV_TIMINGS", ("S_DV_TIMINGS", 12, 4), ("configure", (12, 4))]


def test_a_source_change_to_no_signal_closes_and_reopens_at_the_new_mode():
    first = FakeNode(FMT, [frame(0, 1, fmt_of(T8X6))], timings=[
        T8X6, OSError(errno.ENOLCK, "No locks available")], events={1: SRC_CH_RESOLUTION})
    second = FakeNode(FMT, [frame(0, 2, fmt_of(T12X4))], timings=[T12X4])
    src = V4L2Source("/dev/video9", opener=Opener(first, second), backoff=(0.02, 0.1))
    grab(src)
    with pytest.raises(NoSignal, match=r"no signal .*No locks available.*; reopening in 0.02 s"):
        grab(src)
    assert first.closed == 1 and not src.is_open
    assert grab(src).pixels.shape == (4, 12, 3) and src.mode.refresh_hz == 50  # the timings' rate


def test_a_node_without_edid_dv_timings_or_events_is_read_as_before():
    node = FakeNode(FMT, [frame(0)], edid_errno=errno.ENOTTY)  # a UVC dongle
    src = V4L2Source("/dev/video9", opener=Opener(node))
    assert node.calls == ["open", ("S_EDID", 128), "QUERY_DV_TIMINGS", ("configure", None)]
    assert src.timings is None and grab(src).pixels.shape == (2, 4, 3)
    bad = FakeNode(FMT, edid_errno=errno.EINVAL)  # a receiver that refuses the EDID
    with pytest.raises(OSError, match="Invalid argument"):
        V4L2Source("/dev/video9", opener=Opener(bad))
    assert bad.closed == 1
    with pytest.raises(ValueError, match=r"edid: 100 bytes; must be whole 128-byte blocks"):
        V4L2Source("/dev/video9", opener=Opener(FakeNode(FMT)), edid=bytes(100))
    plain = FakeNode(FMT, [frame(0)])
    V4L2Source("/dev/video9", opener=Opener(plain), edid=None)
    assert ("S_EDID", 128) not in plain.calls


def test_the_run_loop_follows_a_v4l2_source_change():
    import functools

    from bridge import connect_tcp
    from device.runtime import DeviceRuntime
    from tests.device.run_support import ServerThread

    script = [frame(i, i, fmt_of(T8X6 if i < 3 else T12X4)) for i in range(6)]
    node = FakeNode(FMT, script, timings=[T8X6, T12X4], events={3: SRC_CH_RESOLUTION})
    server = ServerThread()
    try:
        runtime = DeviceRuntime(V4L2Source("/dev/video9", opener=Opener(node)), None,
                                lambda action: None,
                                functools.partial(connect_tcp, "127.0.0.1", server.port,
                                                  device_id="pi-01", key=None),
                                deadline_s=5.0)

        async def run():
            await runtime.connect_first()
            await runtime.run(decisions=6)
            await runtime.close()

        asyncio.run(run())
    finally:
        server.stop()
    assert runtime.stats.mode_changes == 1 and runtime.stats.actions == 6
    assert server.shapes == [(6, 8, 3)] * 3 + [(4, 12, 3)] * 3


def test_the_linuxpy_calls_the_real_device_makes_exist_in_the_installed_linuxpy():
    """No /dev/video here: at least every linuxpy name and signature LinuxpyDevice relies on
    is checked against the linuxpy the device extra installs."""
    import inspect

    v4l2 = pytest.importorskip("linuxpy.video.device")
    for name in ("set_edid", "ioctl", "subscribe_event", "deque_event", "get_raw_format",
                 "human_pixel_format", "get_parm", "Device"):
        assert hasattr(v4l2, name), name
    assert list(inspect.signature(v4l2.set_edid).parameters) == ["fd", "edid"]
    assert list(inspect.signature(v4l2.deque_event).parameters) == ["fd"]
    assert list(inspect.signature(v4l2.get_raw_format).parameters) == ["fd", "buffer_type"]
    assert hasattr(v4l2.EventType, "SOURCE_CHANGE")
    assert hasattr(v4l2.BufferType, "VIDEO_CAPTURE") and hasattr(v4l2.PixelFormat, "RGB24")
    for ioctl in ("QUERY_DV_TIMINGS", "S_DV_TIMINGS", "G_DV_TIMINGS"):
        assert hasattr(v4l2.IOC, ioctl), ioctl
    fields = {f[0] for f in v4l2.raw.v4l2_dv_timings().bt._fields_}
    assert {"width", "height", "interlaced", "pixelclock", "hfrontporch", "hsync", "hbackporch",
            "vfrontporch", "vsync", "vbackporch", "il_vfrontporch", "il_vsync", "il_vbackporch",
            "flags"} <= fields  # what the frame-rate calculation reads


def test_the_control_node_of_the_config_reaches_the_capture_device(tmp_path):
    """`[capture] control` (the bridge's subdevice) is where the EDID and DV-timings ioctls go,
    and the capture node is asked for the pipeline's pixel format."""
    from device.capture import v4l2
    from device.config import load_device_config

    path = tmp_path / "device.toml"
    path.write_text('[capture]\ntype = "v4l2"\ndevice = "/dev/video0"\n'
                    'control = "/dev/v4l-subdev0"\n')
    section = load_device_config(path).capture
    assert section.control == "/dev/v4l-subdev0"
    made = []

    class Recorder:
        """Records how it was made; has no signal (the source then retries later)."""

        def __init__(self, device_path, control=None, pixel_format="RGB24"):
            made.append((device_path, control, pixel_format))

        def open(self):
            raise v4l2.NoSignal("no cable")

        def close(self):
            pass

    original = v4l2.LinuxpyDevice
    v4l2.LinuxpyDevice = Recorder
    try:
        v4l2.V4L2Source.from_config(section)
    finally:
        v4l2.LinuxpyDevice = original
    # behind a bridge the node streams what unicam pairs with the UYVY8_1X16 bus format
    assert made == [("/dev/video0", "/dev/v4l-subdev0", "UYVY")]


def test_uyvy_lines_are_cut_out_and_converted_and_unicam_rgb_is_read_as_bgr():
    from device.capture.colour import rgb_to_uyvy, uyvy_to_rgb

    rgb = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3) * 3
    uyvy = rgb_to_uyvy(rgb)  # (4, 12), 12 bytes a line
    fmt = BufferFormat(6, 4, 16, "UYVY")
    padded = np.full((4, 16), 0xEE, np.uint8)
    padded[:, :12] = uyvy
    assert np.array_equal(frame_pixels(padded.tobytes(), fmt), uyvy_to_rgb(uyvy))
    # unicam's "RGB24" is B,G,R in memory (csi_model.rgb_channel_order)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    fmt = BufferFormat(6, 4, 18, "RGB24", rgb_order=(2, 1, 0))
    assert np.array_equal(frame_pixels(bgr.tobytes(), fmt), rgb)


def test_a_mode_the_two_lanes_cannot_carry_is_refused_with_one_warning(caplog):
    from device.capture.edid import CEA_1080P60

    pipeline = type("Pipeline", (), {"bus_format": "UYVY8_1X16", "pixel_format": "UYVY",
                                     "configure": lambda self, w, h: None})()
    node = FakeNode(FMT, [], timings=[CEA_1080P60])
    src = V4L2Source("/dev/video9", opener=Opener(node, node, node), pipeline=pipeline,
                     backoff=(0.01, 0.02))
    assert not src.is_open and "S_DV_TIMINGS" not in [c[0] for c in node.calls
                                                      if isinstance(c, tuple)]
    for _ in range(2):
        with pytest.raises(NoSignal, match="needs 4 CSI-2 lanes"):
            grab(src)
    warnings = [r for r in caplog.records if r.levelname == "WARNING" and "lanes" in r.message]
    assert len(warnings) == 1 and "1920x1080" in warnings[0].message
    assert "the receiver has 2" in warnings[0].message


def test_the_run_loop_warns_once_when_the_picture_goes_and_says_when_it_is_back(caplog):
    from device.runtime import DeviceRuntime

    class Source:
        reads = iter([NoSignal("cable out"), NoSignal("cable out"), None])

        async def next_frame(self):
            item = next(self.reads)
            if item is not None:
                raise item
            raise NoSignal("stop here")  # the third read: a fresh loss after none came back

    class Sink:
        released = 0

        def release_all(self):
            self.released += 1

    async def connect():
        raise OSError("no server in this test")

    runtime = DeviceRuntime(Source(), None, Sink(), connect)
    caplog.set_level("DEBUG", logger="device.runtime")
    for _ in range(3):
        assert asyncio.run(runtime.step()) is None
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "no picture" in warnings[0].message
    assert runtime.stats.no_signal == 3


def test_uyvy_frames_reach_a_gl_encoder_unconverted_and_give_the_cpu_features(egl_context):
    """A UYVY capture is handed on as it is; the GL executor converts it on the GPU, to the
    same features as the frame converted on the CPU."""
    from device.capture.colour import rgb_to_uyvy
    from device.capture.source import UYVYFrame
    from device.gl.executor import GLExecutor
    from device.runtime import DeviceRuntime
    from shaders.compiler import compile_encoder
    from shaders.spec import PRESETS
    from shaders.weights import random_weights

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    fmt = BufferFormat(64, 48, 160, "UYVY")
    lines = np.zeros((48, 160), np.uint8)
    lines[:, :128] = rgb_to_uyvy(rgb)
    node = FakeNode(fmt, [(lines.tobytes(), 0)])
    node.configure = lambda mode: fmt
    src = V4L2Source("/dev/video9", opener=Opener(node), edid=None)
    frame = grab(src)
    assert isinstance(frame, UYVYFrame) and frame.shape == (48, 64, 3)
    assert np.array_equal(frame.uyvy, lines[:, :128])
    spec = PRESETS["miniconv-4"]
    bundle = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "llvmpipe")
    seen = []

    class Recording(GLExecutor):
        def push_uyvy(self, *args, **kw):
            seen.append("uyvy")
            return super().push_uyvy(*args, **kw)

    with Recording(bundle, context=egl_context) as gl:
        runtime = DeviceRuntime(src, gl, lambda action: None, None)
        _, on_gpu = runtime._observation(frame)
    with GLExecutor(bundle, context=egl_context) as gl:
        on_cpu = gl.push_frame(frame.pixels)
    assert seen == ["uyvy"] and np.array_equal(on_gpu, on_cpu)


def test_a_read_returns_well_within_the_units_watchdog():
    """The longest a read can take (the stall wait, then the longest reopen delay) stays well
    below WatchdogSec of the device unit, so a long no-signal period never trips it."""
    import re
    from pathlib import Path

    from device.capture.timing import ReopenBackoff
    from device.capture.v4l2 import DEFAULT_BACKOFF, DEFAULT_STALL_S

    unit = Path(__file__).parents[2] / "firmware/systemd/pinfactory-device.service"
    watchdog_s = float(re.search(r"^WatchdogSec=(\d+)s$", unit.read_text(), re.M)[1])
    assert DEFAULT_STALL_S + DEFAULT_BACKOFF[1] <= watchdog_s * 0.7
    backoff = ReopenBackoff(*DEFAULT_BACKOFF)
    assert max(backoff.schedule() for _ in range(10)) == DEFAULT_BACKOFF[1]


def test_a_width_unicam_would_round_is_refused_before_streaming(caplog):
    from device.capture.edid import Timing

    wxga = Timing(1366, 70, 143, 213, 768, 3, 3, 24, 85_500_000)  # 1366x768@60, 2 lanes fit
    pipeline = type("Pipeline", (), {"bus_format": "UYVY8_1X16", "pixel_format": "UYVY",
                                     "configure": lambda self, w, h: None})()
    node = FakeNode(FMT, [], timings=[wxga])
    src = V4L2Source("/dev/video9", opener=Opener(node), pipeline=pipeline)
    assert not src.is_open
    warnings = [r.message for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "rounds the width to 1368" in warnings[0]
