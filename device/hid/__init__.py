"""USB HID gadget side of the device: descriptors, reports, action mappings, writers.

``descriptors`` is the one definition of the three HID functions; everything else here and
in ``device.usb`` and ``firmware`` reads it.
"""

from device.hid.descriptors import ABS_MOUSE, HID_FUNCTIONS, KEYBOARD, REL_MOUSE, HidFunction
from device.hid.gadget import HidGadgetWriter, LinkState, SendResult, gadget_node, open_node
from device.hid.host import EmulatedHost
from device.hid.mapping import AbsolutePointerMapping, KeyChordMapping, RelativeNudgeMapping
from device.hid.reports import AbsMouseReport, KeyboardLeds, KeyboardReport, RelMouseReport

__all__ = [
    "ABS_MOUSE",
    "HID_FUNCTIONS",
    "KEYBOARD",
    "REL_MOUSE",
    "AbsMouseReport",
    "AbsolutePointerMapping",
    "EmulatedHost",
    "HidFunction",
    "HidGadgetWriter",
    "KeyChordMapping",
    "KeyboardLeds",
    "KeyboardReport",
    "LinkState",
    "RelMouseReport",
    "RelativeNudgeMapping",
    "SendResult",
    "gadget_node",
    "open_node",
]
