"""Display modes, captured frames and the emulated DisplayPort capture.

The emulated source presents a host framebuffer at a display mode (for example 1920x1080 at
60 Hz): the host's window is drawn at a position on an otherwise black desktop, frames come at
the mode's refresh times, frames the consumer was too slow for are counted as dropped, and a
cable that is unplugged (or a host that blanks its output) gives `NoSignal` until plugged again.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PIXEL_FORMATS = {"RGBA8": 4, "RGB8": 3}


@dataclass(frozen=True)
class DisplayMode:
    """A video mode: resolution, refresh rate and pixel format of captured frames."""

    width: int
    height: int
    refresh_hz: float = 60.0
    pixel_format: str = "RGBA8"

    def __post_init__(self) -> None:
        if not (1 <= self.width <= 8192 and 1 <= self.height <= 8192):
            raise ValueError(f"display mode {self.width}x{self.height}: each side must be in "
                             "1..8192")
        if not 1.0 <= self.refresh_hz <= 240.0:
            raise ValueError(f"refresh_hz = {self.refresh_hz}: must be in 1..240")
        if self.pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"pixel_format = {self.pixel_format!r}: must be one of "
                             f"{', '.join(PIXEL_FORMATS)}")

    @property
    def channels(self) -> int:
        return PIXEL_FORMATS[self.pixel_format]

    @property
    def period_s(self) -> float:
        return 1.0 / self.refresh_hz

    def __str__(self) -> str:
        return f"{self.width}x{self.height}@{self.refresh_hz:g}"


def parse_mode(text: str, pixel_format: str = "RGBA8") -> DisplayMode:
    """Parse "1920x1080@60" (refresh optional, default 60)."""
    m = re.fullmatch(r"\s*(\d+)x(\d+)(?:@(\d+(?:\.\d+)?))?\s*", text)
    if not m:
        raise ValueError(f"display mode {text!r}: expected WIDTHxHEIGHT[@HZ], e.g. 1280x720@30")
    return DisplayMode(int(m[1]), int(m[2]), float(m[3] or 60), pixel_format)


@dataclass(frozen=True)
class CapturedFrame:
    """One captured frame: pixels (H, W, channels) uint8, its index in the mode's frame
    sequence and the monotonic capture time."""

    pixels: np.ndarray
    index: int
    t_capture: float


class NoSignal(Exception):
    """The source has no video: cable unplugged, host asleep or mode change in progress."""


class FrameSource:
    """What the run loop reads frames from."""

    mode: DisplayMode

    async def next_frame(self) -> CapturedFrame:
        """The next frame; raises NoSignal while there is no video."""
        raise NotImplementedError

    def close(self) -> None:  # noqa: B027  (sources without resources need nothing)
        pass


@dataclass
class CaptureStats:
    frames: int = 0
    dropped: int = 0
    no_signal: int = 0


@dataclass
class EmulatedDisplayPort(FrameSource):
    """Emulated USB-C DisplayPort capture of a host whose screen is drawn by `render`.

    `render()` returns the host window's pixels (H, W, 3|4) uint8; it is placed at `window_at`
    (x, y) on the mode's desktop. With `realtime`, `next_frame` waits for the next refresh and
    counts the refreshes the consumer missed as dropped; without it every call returns the next
    frame at once (for training-speed emulation). `drop_probability` drops frames on the link
    at random (seeded), as a marginal cable or capture bridge does.
    """

    render: Callable[[], np.ndarray]
    mode: DisplayMode = field(default_factory=lambda: DisplayMode(1920, 1080, 60.0))
    window_at: tuple[int, int] = (0, 0)
    realtime: bool = True
    drop_probability: float = 0.0
    seed: int = 0
    stats: CaptureStats = field(default_factory=CaptureStats)

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_probability < 1.0:
            raise ValueError(f"drop_probability = {self.drop_probability}: must be in [0, 1)")
        self._rng = np.random.default_rng(self.seed)
        self._plugged = True
        self._t0 = time.monotonic()
        self._next_index = 0
        self._desktop = np.zeros((self.mode.height, self.mode.width, self.mode.channels),
                                 np.uint8)
        if self.mode.channels == 4:
            self._desktop[..., 3] = 255

    def unplug(self) -> None:
        """Hot-unplug: no signal until `plug`."""
        self._plugged = False

    def plug(self) -> None:
        """Hot-plug: the frame clock restarts, as a sink re-trains the link."""
        self._plugged = True
        self._t0 = time.monotonic()
        self._next_index = 0

    @property
    def plugged(self) -> bool:
        return self._plugged

    def window_crop(self, height: int, width: int):
        """The crop window covering the host window (for the preprocess pass)."""
        from shaders.preprocess import CropWindow

        return CropWindow(self.window_at[0], self.window_at[1], width, height)

    async def next_frame(self) -> CapturedFrame:
        if not self._plugged:
            self.stats.no_signal += 1
            await asyncio.sleep(self.mode.period_s)
            raise NoSignal(f"no signal on the emulated DisplayPort input ({self.mode})")
        while True:
            index = self._next_index
            if self.realtime:
                due = self._t0 + index * self.mode.period_s
                now = time.monotonic()
                if now < due:
                    await asyncio.sleep(due - now)
                else:
                    late = int((now - due) / self.mode.period_s)
                    if late:  # refreshes that went by while the consumer was busy
                        self.stats.dropped += late
                        index += late
            self._next_index = index + 1
            if self.drop_probability and self._rng.random() < self.drop_probability:
                self.stats.dropped += 1
                continue
            self.stats.frames += 1
            return CapturedFrame(self._compose(), index, time.monotonic())

    def _compose(self) -> np.ndarray:
        window = np.asarray(self.render())
        if window.dtype != np.uint8 or window.ndim != 3 or window.shape[2] not in (3, 4):
            raise ValueError(f"render(): expected uint8 (H, W, 3|4), got {window.dtype} "
                             f"{window.shape}")
        x, y = self.window_at
        h = min(window.shape[0], self.mode.height - y)
        w = min(window.shape[1], self.mode.width - x)
        if h <= 0 or w <= 0:
            raise ValueError(f"window_at = {self.window_at}: outside the {self.mode} desktop")
        self._desktop[y:y + h, x:x + w, :3] = window[:h, :w, :3]
        return self._desktop
