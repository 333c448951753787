"""USB identity of the gadget, its pyusb emulation and host-side discovery."""

from device.usb.identity import GadgetConfig, GadgetConfigError

__all__ = ["GadgetConfig", "GadgetConfigError"]
