"""USB identity of the gadget, its pyusb emulation and host-side discovery."""

from device.usb.identity import GadgetConfig, GadgetConfigError, load_gadget_config

__all__ = ["GadgetConfig", "GadgetConfigError", "load_gadget_config"]
