"""Frames from image files (PNG, JPEG, animated GIF/APNG/WebP frames), in order, optionally
looping, at a given frame rate."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import numpy as np

from device.capture.source import CapturedFrame, DisplayMode, FrameSource, NoSignal


def load_frames(paths: list[str | Path]) -> list[np.ndarray]:
    """Every frame of every file as RGBA8 arrays."""
    from PIL import Image, ImageSequence

    frames = []
    for path in paths:
        try:
            with Image.open(path) as img:
                frames += [np.asarray(f.convert("RGBA")) for f in ImageSequence.Iterator(img)]
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: image not found") from None
        except OSError as exc:
            raise ValueError(f"{path}: not a readable image ({exc})") from None
    if not frames:
        raise ValueError("image source: no frames in the given files")
    return frames


class ImageFileSource(FrameSource):
    """Plays image files as a video; all frames must share one size."""

    def __init__(self, paths: list[str | Path], fps: float = 30.0, loop: bool = True,
                 realtime: bool = True) -> None:
        self.frames = load_frames(paths)
        h, w = self.frames[0].shape[:2]
        for i, f in enumerate(self.frames):
            if f.shape[:2] != (h, w):
                raise ValueError(f"image source: frame {i} is {f.shape[1]}x{f.shape[0]}, "
                                 f"the first is {w}x{h}")
        self.mode = DisplayMode(w, h, fps)
        self.loop = loop
        self.realtime = realtime
        self._i = 0
        self._t0 = time.monotonic()

    @classmethod
    def from_config(cls, section: Any) -> ImageFileSource:
        """The ``files`` plug-in: ``[capture] paths`` at ``fps``, looping."""
        if not section.paths:
            raise ValueError(f"[capture] type = {section.type!r} needs paths = [...], "
                             "at least one image file")
        return cls(section.paths, fps=section.fps)

    async def next_frame(self) -> CapturedFrame:
        if self._i >= len(self.frames) and not self.loop:
            raise NoSignal("image source: end of the files")
        if self.realtime:
            due = self._t0 + self._i * self.mode.period_s
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        frame = self.frames[self._i % len(self.frames)]
        self._i += 1
        return CapturedFrame(frame, self._i - 1, time.monotonic())
