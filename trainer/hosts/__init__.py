"""The hosts layer: the computers the device watches, each played only through the
device's capture and HID reports.

``emulation``: a Gymnasium environment as the host, and the whole split loop on one
machine; ``webhost``: Xvfb, Chromium and MiniWoB++ pages with the host's HID driver.
A new host is a package here. Imports the library layer only (docs/design.md).
"""
