"""Frames from a V4L2 capture device: the TC358743 HDMI/DP-to-CSI bridge on a Pi, or a UVC
dongle. Uses linuxpy (`pip install linuxpy`), imported only when this source is opened.
"""

from __future__ import annotations

import time

import numpy as np

from device.capture.source import CapturedFrame, DisplayMode, FrameSource, NoSignal


class V4L2Source(FrameSource):
    """Reads RGB/RGBA frames from `device` (e.g. /dev/video0 or /dev/pinfactory/capture)."""

    def __init__(self, device: str = "/dev/video0", mode: DisplayMode | None = None) -> None:
        try:
            from linuxpy.video.device import Device, PixelFormat
        except ImportError:
            raise RuntimeError("the V4L2 source needs linuxpy: pip install linuxpy") from None
        self._device = Device(device)
        self._device.open()
        if mode is not None:
            self._device.set_format(1, mode.width, mode.height, PixelFormat.RGB24)
        fmt = self._device.get_format(1)
        self.mode = mode or DisplayMode(fmt.width, fmt.height, 60.0, "RGB8")
        self._frames = iter(self._device)
        self._i = 0

    async def next_frame(self) -> CapturedFrame:
        try:
            frame = next(self._frames)
        except (StopIteration, OSError) as exc:
            raise NoSignal(f"V4L2 capture: no frame ({exc})") from None
        pixels = np.frombuffer(bytes(frame), np.uint8).reshape(self.mode.height, self.mode.width,
                                                                3)
        self._i += 1
        return CapturedFrame(pixels, self._i - 1, time.monotonic())

    def close(self) -> None:
        self._device.close()
