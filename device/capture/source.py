"""Display modes, captured frames and the emulated DisplayPort capture.

The emulated source presents a host framebuffer at a display mode (for example 1920x1080 at
60 Hz): the host's window is drawn at a position on an otherwise black desktop, frames come at
the mode's refresh times, frames the consumer was too slow for are counted as dropped, and a
cable that is unplugged (or a host that blanks its output) gives `NoSignal` until plugged again.
"""

from __future__ import annotations

import re
from abc import abstractmethod
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol, runtime_checkable

import numpy as np

from device.entry_points import resolve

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

    @property
    def shape(self) -> tuple[int, ...]:
        """(H, W, channels) of the frame."""
        return self.pixels.shape


@dataclass(frozen=True, eq=False)
class UYVYFrame:
    """A captured frame as the capture delivered it: UYVY 4:2:2 bytes (H, W*2) and the
    `encoding` (:class:`device.capture.colour.Encoding`) its format's colorimetry names.

    It reads like a :class:`CapturedFrame`: `pixels` is the RGB frame, converted on the CPU
    (:func:`device.capture.colour.decode_uyvy`) the first time it is asked for; a GL encoder
    takes `uyvy` as it is and converts on the GPU (``GLExecutor.push_uyvy``), byte for byte
    the same, so a split run never pays the CPU conversion."""

    uyvy: np.ndarray
    encoding: Any
    index: int
    t_capture: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.uyvy.shape[0], self.uyvy.shape[1] // 2, 3)

    @cached_property
    def pixels(self) -> np.ndarray:
        from device.capture.colour import decode_uyvy

        return decode_uyvy(self.uyvy, self.encoding)


class NoSignal(Exception):
    """The source has no video: cable unplugged, host asleep or mode change in progress."""


@runtime_checkable
class FrameSource(Protocol):
    """What the run loop reads frames from.

    A source reports a mode change (a new resolution, as V4L2's source-change event) simply by
    delivering frames of the new shape: the run loop compares each frame's shape with the
    last and, on a change, re-derives its crop and resets the encoder's frame stack. A source
    needs nothing more than honest frame sizes for that.
    """

    mode: DisplayMode

    @abstractmethod
    async def next_frame(self) -> CapturedFrame:
        """The next frame; raises NoSignal while there is no video."""

    def close(self) -> None:  # noqa: B027  (sources without resources need nothing)
        pass


#: ``[capture] type`` -> ``"module:factory"``; the factory takes the [capture] table
#: (``device.config.CaptureSection``) and returns a FrameSource. Imported only when chosen,
#: so a source's library (linuxpy, an X client) is needed only where it is used.
SOURCES: dict[str, str] = {
    "emulated": "device.capture.emulated:open_emulated",
    "v4l2": "device.capture.v4l2:V4L2Source.from_config",
    "x11": "device.capture.xdisplay:XDisplaySource.from_config",
    "files": "device.capture.files:ImageFileSource.from_config",
}
#: Old names kept working: ``"images"`` is ``"files"``.
SOURCE_ALIASES = {"images": "files"}


def register_source(name: str, target: str) -> None:
    """Add (or replace) the capture plug-in ``name``: ``target`` is ``"module:factory"``
    (``"module:Class.from_config"`` names a classmethod)."""
    SOURCES[name] = target


def open_source(section: Any) -> FrameSource:
    """The source named by ``section.type`` (a ``[capture]`` table), opened."""
    name = SOURCE_ALIASES.get(section.type, section.type)
    if name not in SOURCES:
        raise ValueError(f"[capture] type = {section.type!r}: must be one of "
                         f"{', '.join(SOURCES)}")
    return resolve(SOURCES[name])(section)


class TestPattern:
    """Colour bars over a grey ramp: what the emulated capture shows with no host attached."""

    __test__ = False  # not a pytest test class
    BARS = ((192, 192, 192), (192, 192, 0), (0, 192, 192), (0, 192, 0), (192, 0, 192),
            (192, 0, 0), (0, 0, 192))

    def __init__(self, width: int, height: int) -> None:
        image = np.zeros((height, width, 3), np.uint8)
        split = height * 3 // 4
        columns = np.arange(width) * len(self.BARS) // width
        image[:split] = np.asarray(self.BARS, np.uint8)[columns][None]
        ramp = (np.arange(width) * 255 // max(width - 1, 1)).astype(np.uint8)
        image[split:] = ramp[None, :, None]
        self.image = image

    def __call__(self) -> np.ndarray:
        return self.image
