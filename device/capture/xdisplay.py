"""Frames grabbed from an X display (for example Xvfb running the host application)."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np

from device.capture.source import CapturedFrame, DisplayMode, FrameSource, NoSignal


class XDisplaySource(FrameSource):
    """Grabs the whole screen of X display `display` (e.g. ":99") at up to `fps`."""

    def __init__(self, display: str, fps: float = 30.0) -> None:
        self.display = display
        first = self._grab()
        self.mode = DisplayMode(first.shape[1], first.shape[0], fps)
        self._i = 0
        self._t0 = time.monotonic()

    @classmethod
    def from_config(cls, section: Any) -> XDisplaySource:
        """The ``x11`` plug-in: ``[capture] display`` at ``fps``."""
        return cls(section.display, fps=section.fps)

    def _grab(self) -> np.ndarray:
        from PIL import ImageGrab

        try:
            return np.asarray(ImageGrab.grab(xdisplay=self.display).convert("RGBA"))
        except OSError as exc:
            raise NoSignal(f"X display {self.display}: cannot grab ({exc})") from None

    async def next_frame(self) -> CapturedFrame:
        delay = self._t0 + self._i * self.mode.period_s - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        self._i += 1
        return CapturedFrame(self._grab(), self._i - 1, time.monotonic())
