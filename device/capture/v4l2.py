"""Frames from a V4L2 capture device: the TC358743 HDMI/DP-to-CSI bridge on a Pi, or a UVC
dongle. Uses linuxpy (`pip install linuxpy`), imported only when this source is opened.

The source reads a capture node through a `CaptureDevice` (`LinuxpyDevice` on a real node; any
object with the same methods in tests). What a real driver needs, and does, is handled here:

- **EDID.** An HDMI/DP-to-CSI bridge shows the host no display until it holds an EDID: the
  source loads one (`VIDIOC_S_EDID`, :func:`device.capture.edid.build_edid` by default) that
  advertises the modes the device encodes, once per source, as each load makes the host
  re-detect the display. A node without an EDID (a UVC dongle) answers ENOTTY and is read as is.
- **DV timings.** On every open the timings the receiver detects are queried
  (`VIDIOC_QUERY_DV_TIMINGS`) and, when it reports a signal, set (`VIDIOC_S_DV_TIMINGS`), and the
  buffers are sized to them (a bridge does not scale: the host's mode is the frame size). No
  link, no lock or timings out of range (ENOLINK, ENOLCK, ERANGE) is `NoSignal`, retried with
  the backoff below; an input without DV timings (ENOTTY, ENODATA) skips this step.
- **Source change.** The source subscribes to `V4L2_EVENT_SOURCE_CHANGE` and, before each read,
  dequeues a pending one (`VIDIOC_DQEVENT`); on a resolution change it stops streaming, frees
  the buffers, queries and sets the new timings, allocates buffers at the new size and reports
  the new mode: frames change shape, and the run loop re-derives its crop and resets its frame
  stack.
- **Stride.** A driver may pad every line (`bytesperline` larger than width x 3, as unicam
  aligns lines): frames are cut out of the buffer line by line, never reshaped from it whole.
- **Frame rate.** The mode's refresh rate is the driver's: from the DV timings (pixel clock
  over total pixels per frame, the 1000/1001 reduced rate included) where the driver has them,
  else from `VIDIOC_G_PARM`'s time per frame, else the rate of the configured mode.
- **Media pipeline.** With a media-controller driver (upstream bcm2835-unicam), the links and
  pad formats from the bridge to the video node are set up with media-ctl
  (:class:`device.capture.media_pipeline.MediaPipeline`, made from ``[capture] control``) at
  the DV timings' size, after the timings are set on every open and after every source change.
- **Driver errors.** An error while streaming closes the device and gives `NoSignal`; the next
  reads reopen it after a delay that doubles from `backoff[0]` to `backoff[1]` (a read waits
  out the delay, so a run loop polling on NoSignal does not spin) and is reset by a good frame.
  A gap in the driver's buffer sequence is counted as dropped frames.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from device.capture import csi_model
from device.capture.colour import Encoding, uyvy_to_rgb
from device.capture.edid import Timing, build_edid
from device.capture.media_pipeline import MediaPipeline
from device.capture.source import (
    CapturedFrame,
    DisplayMode,
    FrameSource,
    NoSignal,
    UYVYFrame,
    parse_mode,
)
from device.capture.timing import SRC_CH_RESOLUTION, ReopenBackoff
from device.capture.v4l2_stream import DEFAULT_BUFFERS, MmapStream

log = logging.getLogger(__name__)

# firmware/udev/90-pinfactory.rules links a TC358743 bridge's subdevice here
IMAGE_CONTROL_LINK = "/dev/pinfactory/capture-control"

#: V4L2 pixel formats read, and their bytes per pixel. RGB24 and BGR24 are read in the channel
#: order their fourcc means, or the order a driver really writes (`BufferFormat.rgb_order`:
#: unicam writes B,G,R under both labels, csi_model.rgb_channel_order); UYVY (4:2:2, what a
#: TC358743 sends on two lanes) is converted to RGB as the format's colorimetry fields say.
PIXEL_FORMATS = {"RGB24": 3, "BGR24": 3, "UYVY": 2}
FOURCC_ORDER = {"RGB24": (0, 1, 2), "BGR24": (2, 1, 0)}
# V4L2_PIX_FMT_RGB24, V4L2_PIX_FMT_BGR24, V4L2_PIX_FMT_UYVY
FOURCC_NAMES = {"RGB3": "RGB24", "BGR3": "BGR24", "UYVY": "UYVY"}
FOURCCS = {name: fourcc for fourcc, name in FOURCC_NAMES.items()}
CAN_REDUCE_FPS, REDUCED_FPS = 1 << 1, 1 << 2  # V4L2_DV_FL_* bits of v4l2_bt_timings.flags
#: errno of an ioctl the node does not have: no EDID, DV timings or events on this input.
UNSUPPORTED = {errno.ENOTTY, errno.ENODATA}
#: errno of VIDIOC_QUERY_DV_TIMINGS without a usable signal: no link, no lock, out of range.
NO_SIGNAL = {errno.ENOLINK, errno.ENOLCK, errno.ERANGE}
#: The EDID loaded by default: the modes the device encodes (device.capture.edid).
DEVICE_EDID = build_edid()
#: First and longest delay between reopens, seconds: the longest stays well below the image's
#: WatchdogSec (5 s, firmware/systemd/pinfactory-device.service), so a long no-signal period
#: never lets the watchdog kill a healthy runtime.
DEFAULT_BACKOFF = (0.1, 2.0)
#: The longest one read waits for a frame before it reports a stall (the run loop gets
#: NoSignal and releases held keys; the stream is kept and read again).
DEFAULT_STALL_S = 1.0


@dataclass(frozen=True)
class BufferFormat:
    """The layout of one capture buffer, as `VIDIOC_G_FMT` reports it."""

    width: int
    height: int
    bytes_per_line: int
    pixel_format: str = "RGB24"
    #: where R, G and B are in a 3-byte pixel (None: as the fourcc says)
    rgb_order: tuple[int, int, int] | None = None
    #: struct v4l2_pix_format's colorimetry fields (0: DEFAULT), read for UYVY
    colorspace: int = 0
    ycbcr_enc: int = 0
    quantization: int = 0

    def __post_init__(self) -> None:
        if self.pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel format {self.pixel_format!r} is not read here: the "
                             f"capture must deliver one of {', '.join(PIXEL_FORMATS)}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"capture format {self.width}x{self.height}: each side must be >= 1")
        if self.pixel_format == "UYVY" and self.width % 2:
            raise ValueError(f"capture format {self.width}x{self.height} UYVY: the width must "
                             "be even (two pixels share their chroma)")
        if self.bytes_per_line < self.line_bytes:
            raise ValueError(f"bytes_per_line = {self.bytes_per_line}: less than one "
                             f"{self.width}-pixel line of {self.bytes_per_pixel} bytes "
                             f"({self.line_bytes})")

    @property
    def bytes_per_pixel(self) -> int:
        return PIXEL_FORMATS[self.pixel_format]

    @property
    def line_bytes(self) -> int:
        """Bytes of one line's pixels, without the padding."""
        return self.width * self.bytes_per_pixel

    @property
    def min_bytes(self) -> int:
        """The smallest buffer that holds a frame (the last line need not be padded)."""
        return self.bytes_per_line * (self.height - 1) + self.line_bytes


def _checked_buffer(data: Any, fmt: BufferFormat, used: int | None) -> np.ndarray:
    """The first `used` bytes of a buffer (all when None), refused when shorter than a frame."""
    buf = np.frombuffer(data, np.uint8)
    if used is not None:
        buf = buf[:used]
    if buf.size < fmt.min_bytes:
        raise ValueError(f"capture buffer of {buf.size} bytes: a {fmt.width}x{fmt.height} frame "
                         f"at {fmt.bytes_per_line} bytes per line needs {fmt.min_bytes}")
    return buf


def frame_pixels(data: Any, fmt: BufferFormat, used: int | None = None) -> np.ndarray:
    """The (H, W, 3) RGB pixels of one buffer (its first `used` bytes, all when None),
    skipping each line's padding; always one copy, as the driver refills the buffer once it
    is queued again."""
    if fmt.pixel_format == "UYVY":
        return uyvy_to_rgb(frame_bytes(data, fmt, used), fmt.colorspace, fmt.ycbcr_enc,
                           fmt.quantization)
    buf = _checked_buffer(data, fmt, used)
    lines = np.lib.stride_tricks.as_strided(buf, (fmt.height, fmt.width, 3),
                                            (fmt.bytes_per_line, 3, 1), writeable=False)
    order = fmt.rgb_order or FOURCC_ORDER[fmt.pixel_format]
    if order == (0, 1, 2):
        return np.array(lines)
    return np.ascontiguousarray(lines[..., list(order)] if order != (2, 1, 0)
                                else lines[..., ::-1])


def frame_bytes(data: Any, fmt: BufferFormat, used: int | None = None) -> np.ndarray:
    """One buffer as the source hands it on: UYVY lines (H, W*2) as they are, padding cut
    out (a GL encoder converts them on the GPU), any other format as RGB (`frame_pixels`);
    always one copy."""
    if fmt.pixel_format != "UYVY":
        return frame_pixels(data, fmt, used)
    buf = _checked_buffer(data, fmt, used)
    return np.array(np.lib.stride_tricks.as_strided(
        buf, (fmt.height, fmt.line_bytes), (fmt.bytes_per_line, 1), writeable=False))


def dv_timings_hz(bt: Any) -> float | None:
    """Frames per second of `struct v4l2_bt_timings` `bt`; None when it holds no timings."""
    htotal = bt.width + bt.hfrontporch + bt.hsync + bt.hbackporch
    vtotal = bt.height + bt.vfrontporch + bt.vsync + bt.vbackporch
    if bt.interlaced:
        vtotal += bt.il_vfrontporch + bt.il_vsync + bt.il_vbackporch
    if not (bt.pixelclock and bt.width and bt.height):
        return None
    hz = bt.pixelclock / (htotal * vtotal)
    if bt.flags & CAN_REDUCE_FPS and bt.flags & REDUCED_FPS:
        hz = hz * 1000 / 1001
    return hz


def time_per_frame_hz(numerator: int, denominator: int) -> float | None:
    """Frames per second of a `timeperframe` fraction; None when the driver left it unset."""
    return denominator / numerator if numerator > 0 and denominator > 0 else None


@dataclass(frozen=True)
class FrameRead:
    """The freshest frame a read found: its pixels (already copied out of the driver's
    buffer), the driver's sequence number (None if unknown) and the filled buffers older than
    it that were skipped to reach it."""

    pixels: np.ndarray
    sequence: int | None
    skipped: int = 0


class CaptureDevice(Protocol):
    """What `V4L2Source` needs of a capture node. The ioctls raise OSError with the driver's
    errno (ENOTTY where the node lacks them)."""

    def open(self) -> None:
        """Open the node."""

    def set_edid(self, edid: bytes) -> None:
        """Load `edid` (whole 128-byte blocks) into the receiver: VIDIOC_S_EDID."""

    def query_dv_timings(self) -> Any:
        """The timings the receiver detects (`struct v4l2_bt_timings` fields, as
        :class:`~device.capture.edid.Timing` has them): VIDIOC_QUERY_DV_TIMINGS."""

    def set_dv_timings(self, timings: Any) -> None:
        """Use `timings` (as `query_dv_timings` returns them): VIDIOC_S_DV_TIMINGS."""

    def subscribe_source_change(self) -> None:
        """VIDIOC_SUBSCRIBE_EVENT for V4L2_EVENT_SOURCE_CHANGE."""

    def dequeue_event(self) -> int | None:
        """The `changes` bits of a pending source-change event (VIDIOC_DQEVENT), 0 for another
        event, None when none is pending; never blocks."""

    def stop(self) -> None:
        """Stop streaming and free the buffers (a driver refuses new timings, EBUSY, while
        buffers are allocated)."""

    def configure(self, mode: DisplayMode | None) -> BufferFormat:
        """Ask for RGB24 at `mode`'s size (None: the current size), allocate buffers and start
        streaming (stopping and freeing a stream already running first), and return the format
        the driver settled on."""

    def frame_rate(self) -> float | None:
        """The driver's frames per second, None when it does not say."""

    def get_edid(self) -> bytes:
        """The EDID the receiver holds now (b"" for none): VIDIOC_G_EDID."""

    def read(self, timeout_s: float,
             convert: Callable[[memoryview, int], np.ndarray]) -> FrameRead | None:
        """The freshest filled buffer, given to `convert` (its memory and bytes used) before
        it goes back to the driver; None when `timeout_s` passed without one or an event
        became pending first. OSError when the driver fails."""

    def close(self) -> None:
        """Stop streaming and close the node (safe to call twice)."""


class LinuxpyDevice:
    """A capture node read through linuxpy's V4L2 structures and ioctls, with its own mmap
    buffers (:class:`~device.capture.v4l2_stream.MmapStream`).

    `control` is the node that takes the EDID, DV-timings and event ioctls where the capture
    node does not pass them on to the bridge (a media-controller driver such as upstream
    bcm2835-unicam: the bridge's /dev/v4l-subdevN, whose ioctls have the same numbers);
    None: the capture node itself. It is resolved again at every open, as a udev link may
    point elsewhere after the bridge's driver was reloaded. `buffers` is how many buffers to
    stream with (at least 3).
    """

    def __init__(self, path: str, control: str | None = None, *,
                 buffers: int = DEFAULT_BUFFERS, pixel_format: str = "RGB24") -> None:
        try:
            from linuxpy.video import device as v4l2
        except ImportError:
            raise RuntimeError("the V4L2 source needs linuxpy: pip install linuxpy") from None
        if pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel_format = {pixel_format!r}: expected one of "
                             f"{', '.join(PIXEL_FORMATS)}")
        self._v4l2 = v4l2
        self.path = path
        self.control = control
        self.buffers = buffers
        self.pixel_format = pixel_format
        self._fd: int | None = None
        self._control_fd: int | None = None
        self._stream: MmapStream | None = None

    def open(self) -> None:
        self._fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)
        if self.control is not None:
            control = os.path.realpath(self.control)
            self._control_fd = os.open(control, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def fileno(self) -> int:
        if self._fd is None:
            raise OSError(errno.EBADF, f"{self.path} is not open")
        return self._fd

    def _ctl(self) -> int:
        return self._control_fd if self._control_fd is not None else self.fileno()

    def get_edid(self) -> bytes:
        return self._v4l2.get_edid(self._ctl())

    def set_edid(self, edid: bytes) -> None:
        self._v4l2.set_edid(self._ctl(), edid)

    def query_dv_timings(self) -> Any:
        v4l2 = self._v4l2
        timings = v4l2.raw.v4l2_dv_timings()
        v4l2.ioctl(self._ctl(), v4l2.IOC.QUERY_DV_TIMINGS, timings)
        return timings.bt

    def set_dv_timings(self, timings: Any) -> None:
        v4l2 = self._v4l2
        dv = v4l2.raw.v4l2_dv_timings()
        dv.type = 0  # V4L2_DV_BT_656_1120, the only type there is
        if isinstance(timings, type(dv.bt)):
            dv.bt = timings
        else:  # a Timing: the fields it names
            for name in ("width", "height", "interlaced", "polarities", "pixelclock",
                         "hfrontporch", "hsync", "hbackporch", "vfrontporch", "vsync",
                         "vbackporch", "il_vfrontporch", "il_vsync", "il_vbackporch", "flags"):
                setattr(dv.bt, name, getattr(timings, name))
        v4l2.ioctl(self._ctl(), v4l2.IOC.S_DV_TIMINGS, dv)

    def subscribe_source_change(self) -> None:
        self._v4l2.subscribe_event(self._ctl(), self._v4l2.EventType.SOURCE_CHANGE)

    def dequeue_event(self) -> int | None:
        fd = self._ctl()
        if not select.select([], [], [fd], 0)[2]:  # V4L2 signals a pending event as POLLPRI
            return None
        try:
            event = self._v4l2.deque_event(fd)
        except OSError as exc:
            if exc.errno == errno.ENOENT:  # taken since the select: none pending
                return None
            raise
        if event.type != self._v4l2.EventType.SOURCE_CHANGE:
            return 0
        return int(event.u.src_change.changes)

    def configure(self, mode: DisplayMode | None) -> BufferFormat:
        v4l2 = self._v4l2
        self.stop()  # a new size needs new buffers: stream off, free, allocate again
        fd = self.fileno()
        capture = v4l2.BufferType.VIDEO_CAPTURE
        if mode is None:
            current = v4l2.get_raw_format(fd, capture).fmt.pix
            width, height = current.width, current.height
        else:
            width, height = mode.width, mode.height
        v4l2.set_format(fd, capture, width, height, FOURCCS[self.pixel_format])
        raw = v4l2.get_raw_format(fd, capture).fmt.pix
        fourcc = v4l2.human_pixel_format(raw.pixelformat)
        name = FOURCC_NAMES.get(fourcc, fourcc)  # what S_FMT settled on, maybe not the ask
        order = (csi_model.rgb_channel_order(name, self.driver())
                 if name in FOURCC_ORDER else None)
        fmt = BufferFormat(raw.width, raw.height, raw.bytesperline, name, order,
                           raw.colorspace, raw.ycbcr_enc, raw.quantization)
        self._stream = MmapStream(v4l2, fd, self.buffers)
        self._stream.start()
        return fmt

    def driver(self) -> str:
        """The capture node's driver name (VIDIOC_QUERYCAP), e.g. "unicam" or "vivid"."""
        return self._v4l2.read_capabilities(self.fileno()).driver.decode(errors="replace")

    def frame_rate(self) -> float | None:
        v4l2 = self._v4l2
        try:  # the bridge's timings, on the node that has them (the subdevice with an MC driver)
            timings = v4l2.raw.v4l2_dv_timings()
            v4l2.ioctl(self._ctl(), v4l2.IOC.G_DV_TIMINGS, timings)
            hz = dv_timings_hz(timings.bt)
            if hz:
                return hz
        except (AttributeError, OSError):
            pass  # no DV timings: a UVC dongle
        try:
            parm = v4l2.get_parm(self.fileno(), v4l2.BufferType.VIDEO_CAPTURE)
            t = parm.parm.capture.timeperframe
            return time_per_frame_hz(t.numerator, t.denominator)
        except OSError:
            return None

    def read(self, timeout_s: float,
             convert: Callable[[memoryview, int], np.ndarray]) -> FrameRead | None:
        if self._stream is None or not self._stream.streaming:
            raise OSError(errno.EINVAL, f"{self.path}: not streaming")
        events = [self._control_fd] if self._control_fd is not None else []
        wake = self._stream.wait(timeout_s, events)
        if wake.event or not wake.frame:
            return None  # the caller dequeues the event, or counts the wait as a stall
        taken = self._stream.take_freshest(convert)
        if taken is None:
            return None
        pixels, sequence, skipped = taken
        return FrameRead(pixels, sequence, skipped)

    def stop(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.stop()

    def close(self) -> None:
        try:
            self.stop()
        finally:
            for name in ("_control_fd", "_fd"):
                fd = getattr(self, name)
                setattr(self, name, None)
                if fd is not None:
                    os.close(fd)


def _held_edid(dev: CaptureDevice) -> bytes | None:
    """The EDID `dev`'s receiver holds, None where it cannot say."""
    get = getattr(dev, "get_edid", None)
    if get is None:
        return None
    try:
        return bytes(get())
    except OSError:
        return None


@dataclass
class V4L2Stats:
    """What the V4L2 source counted."""

    frames: int = 0
    dropped: int = 0  # gaps in the driver's buffer sequence and unreadable buffers
    errors: int = 0  # driver errors that closed the device
    reopens: int = 0  # reopens that worked
    failed_reopens: int = 0
    no_signal: int = 0  # opens, and source changes, that found no usable signal
    source_changes: int = 0  # source-change events followed
    stalls: int = 0  # reads that waited `stall_s` without a frame
    edid_loads: int = 0  # EDIDs written (skipped when the receiver already held it)


class V4L2Source(FrameSource):
    """Reads RGB frames from `device` (e.g. /dev/video0 or /dev/pinfactory/capture).

    `mode` asks the driver for a size where the input has no DV timings (and gives the rate
    when the driver reports none); `edid` is loaded into the receiver once (None: leave the
    receiver's own); `opener` opens a `CaptureDevice` for a path (default `LinuxpyDevice`);
    `backoff` is the first and the longest delay, in seconds, between reopen attempts;
    `pipeline` sets up the media graph at the frame size before buffers are allocated (None: a
    node that streams as it is, such as a UVC dongle); `stall_s` is the longest one read waits
    for a frame (events still wake it at once) before it gives `NoSignal`. The
    first open's error is raised, except no signal (the host may be asleep when the device
    boots); later ones, and no signal, give `NoSignal` until a reopen works.

    Reads run in a worker thread, so the event loop (and the systemd watchdog it pings) keeps
    running while the driver is silent; one read returns within `stall_s` plus the backoff's
    longest delay, both well below the image's ``WatchdogSec`` (5 s).
    """

    def __init__(self, device: str = "/dev/video0", mode: DisplayMode | None = None, *,
                 opener: Callable[[str], CaptureDevice] | None = None,
                 backoff: tuple[float, float] = DEFAULT_BACKOFF,
                 edid: bytes | None = DEVICE_EDID,
                 pipeline: MediaPipeline | None = None,
                 stall_s: float = DEFAULT_STALL_S,
                 pixel_format: str = "RGB24",
                 lanes: int = csi_model.ZERO2W_LANES,
                 link_frequency_hz: int = csi_model.LINK_FREQUENCY_HZ) -> None:
        self._backoff = ReopenBackoff(*backoff)
        if edid is not None and (not edid or len(edid) % 128):
            raise ValueError(f"edid: {len(edid)} bytes; must be whole 128-byte blocks")
        if not 0 < stall_s <= 10:
            raise ValueError(f"stall_s = {stall_s}: expected 0 < stall_s <= 10 seconds")
        self.stall_s = stall_s
        self.lanes = lanes
        self.link_frequency_hz = link_frequency_hz
        self._refused: str | None = None
        self.device = device
        self.requested = mode
        self.backoff = backoff
        self.edid = edid
        self.pipeline = pipeline
        self.stats = V4L2Stats()
        self.timings: Any = None  # the DV timings in use, None without them
        self.mode = mode or DisplayMode(1920, 1080, 60.0, "RGB8")  # until the first signal
        self._opener = opener or (lambda path: LinuxpyDevice(path, pixel_format=pixel_format))
        self._dev: CaptureDevice | None = None
        self._edid_loaded = False
        self._events = False
        self._i = 0
        self._last_sequence: int | None = None
        try:
            self._open()
        except NoSignal as exc:
            if self._refused is None:  # a lane refusal has had its warning
                log.warning("%s", exc)
            self._backoff.schedule()

    @classmethod
    def from_config(cls, section: Any) -> V4L2Source:
        """The ``v4l2`` plug-in: ``[capture] device`` at ``mode`` (unset: the device's), its
        EDID, DV timings and events on ``[capture] control`` where set (unset: the image's
        udev link to a TC358743 subdevice, `IMAGE_CONTROL_LINK`, when it exists), and then the
        media pipeline from that subdevice to the device set up with media-ctl."""
        control = getattr(section, "control", None)
        if control is None and os.path.exists(IMAGE_CONTROL_LINK):
            control = IMAGE_CONTROL_LINK
        pipeline = MediaPipeline(control, section.device) if control else None
        # the video node takes the fourcc unicam pairs with the pipeline's bus format
        pixel_format = pipeline.pixel_format if pipeline is not None else "RGB24"
        opener = ((lambda path: LinuxpyDevice(path, control, pixel_format=pixel_format))
                  if control else None)
        return cls(section.device, parse_mode(section.mode, "RGB8") if section.mode else None,
                   opener=opener, pipeline=pipeline, pixel_format=pixel_format)

    @property
    def is_open(self) -> bool:
        return self._dev is not None

    def _open(self) -> None:
        dev = self._opener(self.device)
        try:
            dev.open()
            self._load_edid(dev)
            timings = self._lock_timings(dev)
            self._set_up_pipeline(timings)
            self._events = self._subscribe(dev)
            self._configure(dev, timings)
        except BaseException:
            dev.close()
            raise
        self._dev = dev

    def _load_edid(self, dev: CaptureDevice) -> None:
        if self.edid is None or self._edid_loaded:
            return  # once: every load pulses hot-plug and makes the host re-detect the display
        try:
            if _held_edid(dev) == self.edid:  # a restarted runtime: the receiver has it already
                log.info("V4L2 capture %s: the receiver already holds the EDID", self.device)
            else:
                dev.set_edid(self.edid)
                self.stats.edid_loads += 1
                log.info("V4L2 capture %s: EDID loaded (%d bytes)", self.device,
                         len(self.edid))
        except OSError as exc:
            if exc.errno not in UNSUPPORTED:
                raise
            log.debug("V4L2 capture %s takes no EDID (%s)", self.device, exc)
        self._edid_loaded = True

    def _lock_timings(self, dev: CaptureDevice) -> Any:
        """Query the receiver's timings and set them; None where the input has none."""
        try:
            timings = dev.query_dv_timings()
        except OSError as exc:
            if exc.errno in UNSUPPORTED:
                return None
            if exc.errno in NO_SIGNAL:
                self.stats.no_signal += 1
                raise NoSignal(f"V4L2 capture {self.device}: no signal ({exc})") from None
            raise
        if not (timings.width and timings.height and timings.pixelclock):
            self.stats.no_signal += 1
            raise NoSignal(f"V4L2 capture {self.device}: no signal (zero timings)")
        self._check_lanes(timings)
        dev.set_dv_timings(timings)
        if self.requested and (self.requested.width, self.requested.height) != (
                timings.width, timings.height):
            log.warning("V4L2 capture %s: the host sends %dx%d, not the configured %s (a "
                        "bridge does not scale)", self.device, timings.width, timings.height,
                        self.requested)
        return timings

    def _check_lanes(self, timings: Any) -> None:
        """Refuse, before STREAMON, a mode the CSI-2 link cannot carry, or one whose width
        unicam would round (a bridge behind a media pipeline only): one warning per mode, then
        NoSignal until the host changes it."""
        if self.pipeline is None:
            return
        mode = timings if isinstance(timings, Timing) else Timing(
            timings.width, timings.hfrontporch, timings.hsync, timings.hbackporch,
            timings.height, timings.vfrontporch, timings.vsync, timings.vbackporch,
            timings.pixelclock)
        message = csi_model.refusal(mode, self.lanes, self.link_frequency_hz,
                                    self.pipeline.bus_format)
        if message is None and csi_model.unicam_width(mode.width) != mode.width:
            message = (f"capture mode {mode.width}x{mode.height}: unicam rounds the width to "
                       f"{csi_model.unicam_width(mode.width)} (a multiple of "
                       f"{csi_model.UNICAM_WIDTH_ALIGNMENT}), so the video node and the "
                       "bridge's pad would differ and STREAMON would fail (EPIPE); set the "
                       "host to a mode the EDID lists")
        if message is None:
            self._refused = None
            return
        if message != self._refused:
            log.warning("V4L2 capture %s: %s", self.device, message)
            self._refused = message
        self.stats.no_signal += 1
        raise NoSignal(f"V4L2 capture {self.device}: {message}")

    def _set_up_pipeline(self, timings: Any) -> None:
        """The media graph at the timings' size (or the requested mode's)."""
        if self.pipeline is None:
            return
        size = ((timings.width, timings.height) if timings is not None else
                (self.requested.width, self.requested.height) if self.requested else None)
        if size is None:
            log.warning("V4L2 capture %s: no DV timings and no [capture] mode; the media "
                        "pipeline is left as it is", self.device)
            return
        self.pipeline.configure(*size)

    def _subscribe(self, dev: CaptureDevice) -> bool:
        try:
            dev.subscribe_source_change()
            return True
        except OSError as exc:
            if exc.errno not in UNSUPPORTED | {errno.EINVAL}:
                raise
            return False

    def _configure(self, dev: CaptureDevice, timings: Any) -> None:
        """Buffers at the timings' size (or the requested mode's), and the mode they give."""
        ask = self.requested
        if timings is not None:
            ask = DisplayMode(timings.width, timings.height,
                              self.requested.refresh_hz if self.requested else 60.0, "RGB8")
        fmt = dev.configure(ask)
        hz = dv_timings_hz(timings) if timings is not None else None
        hz = hz or dev.frame_rate()
        if hz is None or not 1.0 <= hz <= 240.0:
            hz = self.requested.refresh_hz if self.requested else 60.0
            log.warning("V4L2 capture %s reports no usable frame rate; assuming %g Hz",
                        self.device, hz)
        self.timings = timings
        self._fmt = fmt
        if fmt.pixel_format == "UYVY":
            self._encoding = Encoding.from_v4l2(fmt.colorspace, fmt.ycbcr_enc, fmt.quantization)
        self.mode = DisplayMode(fmt.width, fmt.height, hz, "RGB8")
        self._last_sequence = None

    def _follow_source_change(self, dev: CaptureDevice) -> None:
        """Re-query and set the timings, reallocate the buffers and take the new mode."""
        self.stats.source_changes += 1
        before = self.mode
        dev.stop()
        try:
            timings = self._lock_timings(dev)
            self._set_up_pipeline(timings)
            self._configure(dev, timings)
        except NoSignal as exc:  # the host went dark: reopen once it is back
            self._close_device()
            self._backoff.schedule()
            raise NoSignal(f"{exc}; reopening in {self._backoff.wait_s:.2f} s") from None
        log.info("V4L2 capture %s: source changed, %s -> %s", self.device, before, self.mode)

    def _lose(self, exc: BaseException) -> NoSignal:
        """Close after a driver error and schedule the reopen."""
        self.stats.errors += 1
        self._close_device()
        wait = self._backoff.schedule()
        return NoSignal(f"V4L2 capture {self.device}: {exc}; reopening in {wait:.2f} s")

    async def _reopen(self) -> None:
        await self._backoff.sleep()
        try:
            self._open()
        except NoSignal as exc:
            self.stats.failed_reopens += 1
            self._backoff.schedule()
            raise NoSignal(f"{exc}; next try in {self._backoff.wait_s:.2f} s") from None
        except (OSError, ValueError) as exc:
            self.stats.failed_reopens += 1
            self._backoff.schedule()
            raise NoSignal(f"V4L2 capture {self.device}: reopen failed ({exc}); next try in "
                           f"{self._backoff.wait_s:.2f} s") from None
        self.stats.reopens += 1
        log.info("V4L2 capture %s reopened at %s", self.device, self.mode)

    async def next_frame(self) -> CapturedFrame:
        if self._dev is None:
            await self._reopen()
        return await asyncio.to_thread(self._read_frame)

    def _read_frame(self) -> CapturedFrame:
        """Wait for the freshest frame, following events as they come (worker thread)."""
        dev = self._dev
        assert dev is not None
        deadline = time.monotonic() + self.stall_s
        try:
            while True:
                changes = dev.dequeue_event() if self._events else None
                if changes is not None and changes & SRC_CH_RESOLUTION:
                    self._follow_source_change(dev)
                got = dev.read(max(0.0, deadline - time.monotonic()),
                               lambda data, used, fmt=self._fmt: frame_bytes(data, fmt, used))
                if got is not None:
                    break
                if time.monotonic() >= deadline:
                    raise self._stalled(dev)
        except OSError as exc:
            raise self._lose(exc) from None
        except ValueError as exc:  # a short (corrupt) buffer: that frame is lost, not the device
            self.stats.dropped += 1
            self._last_sequence = None  # its sequence number went with it: no gap to count
            raise NoSignal(f"V4L2 capture {self.device}: {exc}") from None
        pixels, sequence = got.pixels, got.sequence
        self.stats.dropped += got.skipped
        if sequence is not None:
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.stats.dropped += sequence - self._last_sequence - 1 - got.skipped
            self._last_sequence = sequence
        self._backoff.reset()
        self.stats.frames += 1
        self._i += 1
        if self._fmt.pixel_format == "UYVY":  # converted where the encoder runs (the GPU)
            return UYVYFrame(pixels, self._encoding, self._i - 1, time.monotonic())
        return CapturedFrame(pixels, self._i - 1, time.monotonic())

    def _stalled(self, dev: CaptureDevice) -> NoSignal:
        """No frame for `stall_s` and no event: a receiver that lost its signal without saying
        so is closed and reopened; one that still locks keeps its stream."""
        self.stats.stalls += 1
        if self.timings is not None:
            try:
                dev.query_dv_timings()
            except OSError as exc:
                if exc.errno in NO_SIGNAL:
                    self.stats.no_signal += 1
                    self._close_device()
                    self._backoff.schedule()
                    return NoSignal(f"V4L2 capture {self.device}: no frame for "
                                    f"{self.stall_s:g} s and no signal ({exc}); reopening in "
                                    f"{self._backoff.wait_s:.2f} s")
                if exc.errno not in UNSUPPORTED:
                    raise
        return NoSignal(f"V4L2 capture {self.device}: no frame for {self.stall_s:g} s")

    def _close_device(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            try:
                dev.close()
            except OSError as exc:  # a device that is gone cannot be closed cleanly
                log.debug("closing %s: %s", self.device, exc)

    def close(self) -> None:
        self._close_device()
