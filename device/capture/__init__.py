"""Frame sources: what the device sees of the host's screen.

`EmulatedDisplayPort` stands in for the USB-C DisplayPort capture path in CI; file, X display
and V4L2 sources read real pixels.
"""

from device.capture.source import (
    CapturedFrame,
    DisplayMode,
    EmulatedDisplayPort,
    FrameSource,
    NoSignal,
    parse_mode,
)

__all__ = ["CapturedFrame", "DisplayMode", "EmulatedDisplayPort", "FrameSource", "NoSignal",
           "parse_mode"]
