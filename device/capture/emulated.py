"""The emulated USB-C DisplayPort capture: a host window drawn on a desktop at a display mode.

The source presents a host framebuffer at a display mode (for example 1920x1080 at 60 Hz): the
host's window is drawn at a position on an otherwise black desktop, frames come at the mode's
refresh times, frames the consumer was too slow for are counted as dropped, and a cable that is
unplugged (or a host that blanks its output) gives `NoSignal` until plugged again.

Every frame is a fresh buffer, repainted whole: no frame shares memory with another, so a frame
the consumer keeps never changes when the next is captured, and a window that shrinks or moves
leaves no stale pixels behind.

Mode changes are reported as V4L2 reports them. Assigning `source.mode` (a host switching its
output) queues a `SourceChange` event, as a capture bridge raises `V4L2_EVENT_SOURCE_CHANGE`
with `V4L2_EVENT_SRC_CH_RESOLUTION`; `dequeue_event` returns it once (VIDIOC_DQEVENT). As with a
V4L2 subscription of depth one, changes made before the event is dequeued merge into one event
that carries the newest sequence number and mode. `stats.source_changes` counts every change.
The frame clock restarts at the new refresh rate: the next frame is index 0 at the new size,
refreshes of the old mode that went unread count as dropped, and a consumer waiting for an old
refresh is woken to wait on the new clock instead.

With ``wire_format="UYVY"`` every frame crosses the link as a TC358743 delivers it: the desktop
is encoded to UYVY (`device.capture.colour.rgb_to_uyvy`: 4:2:2 chroma, the encoding's range)
and decoded back (`decode_uyvy`), so a consumer (and training, through this source or
`trainer.library.uyvy_torch`) sees exactly the pixels the V4L2 source would give; `last_uyvy` keeps
the bus bytes of the last frame for a consumer that converts on the GPU (`GLExecutor.push_uyvy`).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from device.capture.colour import TC358743_UYVY, Encoding, decode_uyvy, rgb_to_uyvy
from device.capture.source import (
    CapturedFrame,
    DisplayMode,
    FrameSource,
    NoSignal,
    TestPattern,
    parse_mode,
)
from device.capture.timing import (  # noqa: F401  (re-exported: the emulated source's events)
    SRC_CH_RESOLUTION,
    V4L2_EVENT_SOURCE_CHANGE,
    CaptureStats,
    RefreshClock,
    SourceChange,
    SourceChanges,
)


class EmulatedDisplayPort(FrameSource):
    """Emulated USB-C DisplayPort capture of a host whose screen is drawn by `render`.

    `render()` returns the host window's pixels (H, W, 3|4) uint8; it is placed at `window_at`
    (x, y) on the mode's desktop and clipped to it. With `realtime`, `next_frame` waits for the
    next refresh and counts the refreshes the consumer missed as dropped; without it every call
    returns the next frame at once (for training-speed emulation). `drop_probability` drops
    frames on the link at random (seeded), as a marginal cable or capture bridge does.
    `wire_format` is "RGB" (frames as rendered) or "UYVY" (frames through the capture bridge's
    4:2:2 Y'CbCr bus in `encoding`, BT.601 limited range by default; the mode's width must be
    even).
    """

    WIRE_FORMATS = ("RGB", "UYVY")

    def __init__(self, render: Callable[[], np.ndarray], mode: DisplayMode | None = None,
                 window_at: tuple[int, int] = (0, 0), realtime: bool = True,
                 drop_probability: float = 0.0, seed: int = 0,
                 stats: CaptureStats | None = None, wire_format: str = "RGB",
                 encoding: Encoding = TC358743_UYVY) -> None:
        if not 0.0 <= drop_probability < 1.0:
            raise ValueError(f"drop_probability = {drop_probability}: must be in [0, 1)")
        if wire_format not in self.WIRE_FORMATS:
            raise ValueError(f"wire_format = {wire_format!r}: must be one of "
                             f"{', '.join(self.WIRE_FORMATS)}")
        self.wire_format = wire_format
        self.encoding = encoding
        self.last_uyvy: np.ndarray | None = None  # bus bytes (H, W*2) of the last UYVY frame
        self.render = render
        self.window_at = window_at
        self.realtime = realtime
        self.drop_probability = drop_probability
        self.seed = seed
        self.stats = stats if stats is not None else CaptureStats()
        self._rng = np.random.default_rng(seed)
        self._plugged = True
        self._epoch = 0  # bumped whenever the frame clock restarts
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        self._changes = SourceChanges()
        self._clock = RefreshClock(1.0)
        self._use_mode(mode or DisplayMode(1920, 1080, 60.0))

    # --- mode and source-change events -------------------------------------------------------

    @property
    def mode(self) -> DisplayMode:
        """The mode frames are captured at; assigning one is a mode change (see the module)."""
        return self._mode

    @mode.setter
    def mode(self, mode: DisplayMode | str) -> None:
        self.set_mode(mode)

    def set_mode(self, mode: DisplayMode | str) -> bool:
        """Switch to `mode` (a DisplayMode or "WxH[@HZ]"); returns False, and reports nothing,
        when it is the mode already in use."""
        if isinstance(mode, str):
            mode = parse_mode(mode, self._mode.pixel_format)
        if not isinstance(mode, DisplayMode):
            raise TypeError(f"mode = {mode!r}: expected a DisplayMode or 'WIDTHxHEIGHT[@HZ]'")
        if mode == self._mode:
            return False
        self._count_missed()
        self._use_mode(mode)
        self._changes.report(mode)
        self.stats.source_changes += 1
        return True

    def dequeue_event(self) -> SourceChange | None:
        """The pending source-change event, once; None when there is none."""
        return self._changes.dequeue()

    @property
    def events_pending(self) -> int:
        """Events waiting to be dequeued (0 or 1, as V4L2's `pending`)."""
        return self._changes.pending

    def _use_mode(self, mode: DisplayMode) -> None:
        if self.wire_format == "UYVY" and mode.width % 2:
            raise ValueError(f"display mode {mode}: UYVY needs an even width (pixel pairs "
                             "share their chroma)")
        blank = np.zeros((mode.height, mode.width, mode.channels), np.uint8)
        if mode.channels == 4:
            blank[..., 3] = 255
        blank.flags.writeable = False  # only ever copied
        self._mode, self._blank = mode, blank
        self._restart_clock()

    def _count_missed(self) -> None:
        """Count as dropped the refreshes of the old mode that no consumer read."""
        if self.realtime and self._plugged:
            self.stats.dropped += self._clock.unread(time.monotonic())

    def _restart_clock(self) -> None:
        self._clock.restart(self._mode.period_s)
        self._epoch += 1
        self._wake_waiters()

    def _wake_waiters(self) -> None:
        # A consumer waiting for a refresh of the old clock stops waiting now (the source may
        # be switched from another thread, hence call_soon_threadsafe).
        for loop, wake in list(self._waiters):
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # that loop is closed: nobody is waiting on it any more
                self._waiters.discard((loop, wake))

    async def _sleep_until(self, due: float) -> bool:
        """Wait until monotonic time `due`; False if woken early by a clock restart or unplug."""
        waiter = (asyncio.get_running_loop(), asyncio.Event())
        self._waiters.add(waiter)
        try:
            await asyncio.wait_for(waiter[1].wait(), due - time.monotonic())
        except TimeoutError:
            return True
        finally:
            self._waiters.discard(waiter)
        return False

    # --- hot-plug ----------------------------------------------------------------------------

    def unplug(self) -> None:
        """Hot-unplug: no signal until `plug`."""
        self._plugged = False
        self._wake_waiters()

    def plug(self) -> None:
        """Hot-plug: the frame clock restarts, as a sink re-trains the link."""
        self._plugged = True
        self._restart_clock()

    @property
    def plugged(self) -> bool:
        return self._plugged

    def window_crop(self, height: int, width: int):
        """The crop window covering the host window (for the preprocess pass)."""
        from shaders.preprocess import CropWindow

        return CropWindow(self.window_at[0], self.window_at[1], width, height)

    # --- frames ------------------------------------------------------------------------------

    async def next_frame(self) -> CapturedFrame:
        while True:
            if not self._plugged:
                self.stats.no_signal += 1
                await asyncio.sleep(self._mode.period_s)
                raise NoSignal(f"no signal on the emulated DisplayPort input ({self._mode})")
            epoch = self._epoch
            if self.realtime:
                due = self._clock.due()
                if time.monotonic() < due:
                    woke_early = not await self._sleep_until(due)
                    if woke_early or epoch != self._epoch or not self._plugged:
                        continue  # mode change or hot-plug while waiting: that refresh is void
                # refreshes that went by while the consumer was busy count as dropped
                index, skipped = self._clock.take(time.monotonic())
                self.stats.dropped += skipped
            else:
                index, _ = self._clock.take(None)
            if self.drop_probability and self._rng.random() < self.drop_probability:
                self.stats.dropped += 1
                continue
            self.stats.frames += 1
            return CapturedFrame(self._compose(), index, time.monotonic())

    def _compose(self) -> np.ndarray:
        """A fresh desktop at the current mode with the host window drawn on it."""
        window = np.asarray(self.render())
        if window.dtype != np.uint8 or window.ndim != 3 or window.shape[2] not in (3, 4):
            raise ValueError(f"render(): expected uint8 (H, W, 3|4), got {window.dtype} "
                             f"{window.shape}")
        x, y = self.window_at
        h = min(window.shape[0], self._mode.height - y)
        w = min(window.shape[1], self._mode.width - x)
        if x < 0 or y < 0 or h <= 0 or w <= 0:
            raise ValueError(f"window_at = {self.window_at}: outside the {self._mode} desktop")
        desktop = self._blank.copy()
        desktop[y:y + h, x:x + w, :3] = window[:h, :w, :3]
        if self.wire_format == "UYVY":
            bus = rgb_to_uyvy(np.ascontiguousarray(desktop[..., :3]), self.encoding)
            desktop[..., :3] = decode_uyvy(bus, self.encoding)
            self.last_uyvy = bus
        return desktop


def open_emulated(section: Any, realtime: bool = True) -> FrameSource:
    """The ``emulated`` source: the test pattern at ``section.mode`` (default 640x480@60),
    delivered at the mode's refresh rate."""
    mode = parse_mode(section.mode or "640x480@60")
    return EmulatedDisplayPort(TestPattern(mode.width, mode.height), mode, realtime=realtime)
