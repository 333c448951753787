"""Frames from a V4L2 capture device: the TC358743 HDMI/DP-to-CSI bridge on a Pi, or a UVC
dongle. Uses linuxpy (`pip install linuxpy`), imported only when this source is opened.

The source reads a capture node through a `CaptureDevice` (`LinuxpyDevice` on a real node; any
object with the same four methods in tests). Three things a real driver does are handled here:

- **Stride.** A driver may pad every line (`bytesperline` larger than width x 3, as unicam
  aligns lines): frames are cut out of the buffer line by line, never reshaped from it whole.
- **Frame rate.** The mode's refresh rate is the driver's: from the DV timings (pixel clock
  over total pixels per frame, the 1000/1001 reduced rate included) where the driver has them,
  else from `VIDIOC_G_PARM`'s time per frame, else the rate of the configured mode.
- **Driver errors.** An error while streaming closes the device and gives `NoSignal`; the next
  reads reopen it after a delay that doubles from `backoff[0]` to `backoff[1]` (a read waits
  out the delay, so a run loop polling on NoSignal does not spin) and is reset by a good frame.
  A gap in the driver's buffer sequence is counted as dropped frames.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from device.capture.source import (
    CapturedFrame,
    DisplayMode,
    FrameSource,
    NoSignal,
    parse_mode,
)

log = logging.getLogger(__name__)

#: V4L2 pixel formats read, and the order of their bytes' channels as RGB indices.
PIXEL_FORMATS = {"RGB24": (0, 1, 2), "BGR24": (2, 1, 0)}
FOURCC_NAMES = {"RGB3": "RGB24", "BGR3": "BGR24"}  # V4L2_PIX_FMT_RGB24, V4L2_PIX_FMT_BGR24
CAN_REDUCE_FPS, REDUCED_FPS = 1 << 1, 1 << 2  # V4L2_DV_FL_* bits of v4l2_bt_timings.flags


@dataclass(frozen=True)
class BufferFormat:
    """The layout of one capture buffer, as `VIDIOC_G_FMT` reports it."""

    width: int
    height: int
    bytes_per_line: int
    pixel_format: str = "RGB24"

    def __post_init__(self) -> None:
        if self.pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel format {self.pixel_format!r} is not read here: the "
                             f"capture must deliver one of {', '.join(PIXEL_FORMATS)}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"capture format {self.width}x{self.height}: each side must be >= 1")
        if self.bytes_per_line < self.width * 3:
            raise ValueError(f"bytes_per_line = {self.bytes_per_line}: less than one "
                             f"{self.width}-pixel line of 3 bytes ({self.width * 3})")

    @property
    def min_bytes(self) -> int:
        """The smallest buffer that holds a frame (the last line need not be padded)."""
        return self.bytes_per_line * (self.height - 1) + self.width * 3


def frame_pixels(data: Any, fmt: BufferFormat) -> np.ndarray:
    """The (H, W, 3) RGB pixels of one buffer, skipping each line's padding; always a copy,
    as the driver refills the buffer once it is queued again."""
    buf = np.frombuffer(data, np.uint8)
    if buf.size < fmt.min_bytes:
        raise ValueError(f"capture buffer of {buf.size} bytes: a {fmt.width}x{fmt.height} frame "
                         f"at {fmt.bytes_per_line} bytes per line needs {fmt.min_bytes}")
    lines = np.lib.stride_tricks.as_strided(buf, (fmt.height, fmt.width, 3),
                                            (fmt.bytes_per_line, 3, 1), writeable=False)
    order = PIXEL_FORMATS[fmt.pixel_format]
    return np.array(lines if order == (0, 1, 2) else lines[..., list(order)])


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


class CaptureDevice(Protocol):
    """What `V4L2Source` needs of a capture node."""

    def configure(self, mode: DisplayMode | None) -> BufferFormat:
        """Open the node, ask for RGB24 at `mode` (None: the current size), and return the
        format the driver settled on."""

    def frame_rate(self) -> float | None:
        """The driver's frames per second, None when it does not say."""

    def read(self) -> tuple[Any, int | None]:
        """The next filled buffer and its sequence number (None if unknown); OSError when the
        driver fails."""

    def close(self) -> None:
        """Stop streaming and close the node (safe to call twice)."""


class LinuxpyDevice:
    """A capture node read through linuxpy."""

    def __init__(self, path: str) -> None:
        try:
            from linuxpy.video import device as v4l2
        except ImportError:
            raise RuntimeError("the V4L2 source needs linuxpy: pip install linuxpy") from None
        self._v4l2 = v4l2
        self.path = path
        self._device = v4l2.Device(path)
        self._frames: Any = None

    def configure(self, mode: DisplayMode | None) -> BufferFormat:
        v4l2 = self._v4l2
        self._device.open()
        capture = v4l2.BufferType.VIDEO_CAPTURE
        if mode is None:
            current = self._device.get_format(capture)
            width, height = current.width, current.height
        else:
            width, height = mode.width, mode.height
        self._device.set_format(capture, width, height, v4l2.PixelFormat.RGB24)
        raw = v4l2.get_raw_format(self._device.fileno(), capture).fmt.pix
        fourcc = v4l2.human_pixel_format(raw.pixelformat)
        name = FOURCC_NAMES.get(fourcc, fourcc)  # what S_FMT settled on, maybe not RGB24
        self._frames = iter(self._device)
        return BufferFormat(raw.width, raw.height, raw.bytesperline, name)

    def frame_rate(self) -> float | None:
        v4l2 = self._v4l2
        try:
            timings = v4l2.raw.v4l2_dv_timings()
            v4l2.ioctl(self._device.fileno(), v4l2.IOC.G_DV_TIMINGS, timings)
            hz = dv_timings_hz(timings.bt)
            if hz:
                return hz
        except (AttributeError, OSError):
            pass  # no DV timings: a UVC dongle, or a linuxpy without them
        try:
            parm = v4l2.get_parm(self._device.fileno(), v4l2.BufferType.VIDEO_CAPTURE)
            t = parm.parm.capture.timeperframe
            return time_per_frame_hz(t.numerator, t.denominator)
        except OSError:
            return None

    def read(self) -> tuple[Any, int | None]:
        try:
            frame = next(self._frames)
        except StopIteration:
            raise OSError(f"{self.path}: the capture stream ended") from None
        except self._v4l2.V4L2Error as exc:
            raise OSError(f"{self.path}: {exc}") from None
        return frame.data, getattr(getattr(frame, "buff", None), "sequence", None)

    def close(self) -> None:
        frames, self._frames = self._frames, None
        try:
            if frames is not None:
                frames.close()  # leaves linuxpy's capture context: stream off, buffers freed
        finally:
            self._device.close()


@dataclass
class V4L2Stats:
    """What the V4L2 source counted."""

    frames: int = 0
    dropped: int = 0  # gaps in the driver's buffer sequence and unreadable buffers
    errors: int = 0  # driver errors that closed the device
    reopens: int = 0  # reopens that worked
    failed_reopens: int = 0


class V4L2Source(FrameSource):
    """Reads RGB frames from `device` (e.g. /dev/video0 or /dev/pinfactory/capture).

    `mode` asks the driver for a size (and gives the rate when the driver reports none);
    `opener` opens a `CaptureDevice` for a path (default `LinuxpyDevice`); `backoff` is the
    first and the longest delay, in seconds, between reopen attempts. The first open's error
    is raised; later ones give `NoSignal` until a reopen works.
    """

    def __init__(self, device: str = "/dev/video0", mode: DisplayMode | None = None, *,
                 opener: Callable[[str], CaptureDevice] | None = None,
                 backoff: tuple[float, float] = (0.1, 5.0)) -> None:
        if not 0 < backoff[0] <= backoff[1]:
            raise ValueError(f"backoff = {backoff}: expected 0 < first <= longest seconds")
        self.device = device
        self.requested = mode
        self.backoff = backoff
        self.stats = V4L2Stats()
        self._opener = opener or LinuxpyDevice
        self._dev: CaptureDevice | None = None
        self._delay = backoff[0]
        self._retry_at = 0.0
        self._i = 0
        self._last_sequence: int | None = None
        self._open()

    @classmethod
    def from_config(cls, section: Any) -> V4L2Source:
        """The ``v4l2`` plug-in: ``[capture] device`` at ``mode`` (unset: the device's)."""
        return cls(section.device, parse_mode(section.mode, "RGB8") if section.mode else None)

    @property
    def is_open(self) -> bool:
        return self._dev is not None

    def _open(self) -> None:
        dev = self._opener(self.device)
        try:
            fmt = dev.configure(self.requested)
            hz = dev.frame_rate()
        except BaseException:
            dev.close()
            raise
        if hz is None or not 1.0 <= hz <= 240.0:
            hz = self.requested.refresh_hz if self.requested else 60.0
            log.warning("V4L2 capture %s reports no usable frame rate; assuming %g Hz",
                        self.device, hz)
        self._fmt = fmt
        self.mode = DisplayMode(fmt.width, fmt.height, hz, "RGB8")
        self._dev = dev
        self._last_sequence = None

    def _lose(self, exc: BaseException) -> NoSignal:
        """Close after a driver error and schedule the reopen."""
        self.stats.errors += 1
        self._close_device()
        self._schedule_retry()
        return NoSignal(f"V4L2 capture {self.device}: {exc}; reopening in {self._wait:.2f} s")

    def _schedule_retry(self) -> None:
        self._wait = self._delay
        self._retry_at = time.monotonic() + self._delay
        self._delay = min(self._delay * 2, self.backoff[1])

    async def _reopen(self) -> None:
        await asyncio.sleep(max(0.0, self._retry_at - time.monotonic()))
        try:
            self._open()
        except (OSError, ValueError) as exc:
            self.stats.failed_reopens += 1
            self._schedule_retry()
            raise NoSignal(f"V4L2 capture {self.device}: reopen failed ({exc}); next try in "
                           f"{self._wait:.2f} s") from None
        self.stats.reopens += 1
        log.info("V4L2 capture %s reopened at %s", self.device, self.mode)

    async def next_frame(self) -> CapturedFrame:
        if self._dev is None:
            await self._reopen()
        assert self._dev is not None
        try:
            data, sequence = self._dev.read()
        except OSError as exc:
            raise self._lose(exc) from None
        if sequence is not None:
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.stats.dropped += sequence - self._last_sequence - 1
            self._last_sequence = sequence
        try:
            pixels = frame_pixels(data, self._fmt)
        except ValueError as exc:  # a short (corrupt) buffer: that frame is lost, not the device
            self.stats.dropped += 1
            raise NoSignal(f"V4L2 capture {self.device}: {exc}") from None
        self._delay = self.backoff[0]
        self.stats.frames += 1
        self._i += 1
        return CapturedFrame(pixels, self._i - 1, time.monotonic())

    def _close_device(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            try:
                dev.close()
            except OSError as exc:  # a device that is gone cannot be closed cleanly
                log.debug("closing %s: %s", self.device, exc)

    def close(self) -> None:
        self._close_device()
