"""Frame sources: what the device sees of the host's screen.

`EmulatedDisplayPort` stands in for the USB-C DisplayPort capture path in CI; file, X display
and V4L2 sources read real pixels. Each is a `FrameSource` plug-in, opened by its
``[capture] type`` name from `SOURCES` (`open_source`; `register_source` adds one).
"""

from device.capture.emulated import EmulatedDisplayPort, SourceChange
from device.capture.source import (
    SOURCES,
    CapturedFrame,
    DisplayMode,
    FrameSource,
    NoSignal,
    open_source,
    parse_mode,
    register_source,
)

__all__ = ["SOURCES", "CapturedFrame", "DisplayMode", "EmulatedDisplayPort", "FrameSource",
           "NoSignal", "SourceChange", "open_source", "parse_mode", "register_source"]
