"""The real host computer: Xvfb, Chromium running MiniWoB++ task pages, and the host's USB HID
driver, played only through the device's screen capture and HID reports (see docs/webhost.md).
"""
