"""How often the host polls a HID function's interrupt IN endpoint, and so how long a report
written to ``/dev/hidgN`` may wait before the host takes it.

f_hid keeps one IN request (``f_hidg_write``: a non-blocking write gets ``-EAGAIN`` while
``write_pending`` is set; ``f_hidg_req_complete`` clears it when the host has taken the report).
The host takes it at its next poll of the endpoint, one endpoint period after the last:

* full and low speed: ``bInterval`` frames of 1 ms (USB 2.0, 9.6.6, Table 9-13: 1..255);
* high speed and faster: 2^(bInterval-1) microframes of 125 µs (bInterval 1..16).

f_hid's descriptors give the IN endpoint ``bInterval`` 10 at full speed and 4 at high and
super speed (``hidg_fs_in_ep_desc``, ``hidg_hs_in_ep_desc``, ``hidg_ss_in_ep_desc``; since the
configfs ``interval`` attribute, ``hidg_bind`` applies those defaults unless it is written,
which the gadget setup does not): 10 ms at full speed, 1 ms at high speed. The negotiated speed
is the UDC's ``current_speed`` in sysfs (udc-core's ``current_speed_show``, the names of
``usb_speed_string``), read again at every open of the node since a re-plug may change it.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Where the UDCs are listed (udc-core's ``udc_class``).
UDC_SYSFS = "/sys/class/udc"
#: ``usb_speed_string`` names (drivers/usb/common/common.c) that poll in 1 ms frames.
FRAME_SPEEDS = frozenset({"low-speed", "full-speed"})
#: ... and those that poll in 125 µs microframes.
MICROFRAME_SPEEDS = frozenset({"high-speed", "wireless", "super-speed", "super-speed-plus"})
#: f_hid's IN endpoint bInterval by speed when the configfs ``interval`` is not written.
F_HID_FS_INTERVAL, F_HID_HS_INTERVAL = 10, 4
FRAME_S, MICROFRAME_S = 1e-3, 125e-6


def poll_interval_s(speed: str, b_interval: int) -> float:
    """The host's polling period of an interrupt endpoint, in seconds; ValueError naming
    the field, the value and the allowed range for a speed or bInterval that has none."""
    if isinstance(b_interval, bool) or not isinstance(b_interval, int):
        raise ValueError(f"bInterval = {b_interval!r}: expected an integer")
    if speed in FRAME_SPEEDS:
        if not 1 <= b_interval <= 255:
            raise ValueError(f"bInterval = {b_interval}: out of range 1..255 at {speed}")
        return b_interval * FRAME_S
    if speed in MICROFRAME_SPEEDS:
        if not 1 <= b_interval <= 16:
            raise ValueError(f"bInterval = {b_interval}: out of range 1..16 at {speed}")
        return MICROFRAME_S * 2 ** (b_interval - 1)
    known = ", ".join(sorted(FRAME_SPEEDS | MICROFRAME_SPEEDS))
    raise ValueError(f"speed = {speed!r}: not a USB speed ({known})")


def f_hid_interval(speed: str) -> int:
    """f_hid's default IN endpoint bInterval at ``speed``."""
    return F_HID_FS_INTERVAL if speed in FRAME_SPEEDS else F_HID_HS_INTERVAL


def udc_speed(udc: str | None = None, sysfs: str | os.PathLike[str] | None = None
              ) -> str | None:
    """The speed the UDC ``udc`` (or the first listed) negotiated, as sysfs names it
    ("full-speed", "high-speed", ...); None where there is no UDC (an emulated node)."""
    root = Path(sysfs if sysfs is not None else UDC_SYSFS)
    try:
        name = udc if udc is not None else min(p.name for p in root.iterdir())
        return (root / name / "current_speed").read_text().strip()
    except (OSError, ValueError):  # no sysfs, no UDC (min of nothing), no such UDC
        return None


def gadget_poll_interval_s(udc: str | None = None,
                           sysfs: str | os.PathLike[str] | None = None) -> float | None:
    """The polling period of an f_hid IN endpoint on ``udc`` now: None with no UDC; the
    full-speed period (the longest) while the speed is "UNKNOWN" (not enumerated yet)."""
    speed = udc_speed(udc, sysfs)
    if speed is None:
        return None
    if speed not in FRAME_SPEEDS | MICROFRAME_SPEEDS:
        speed = "full-speed"
    return poll_interval_s(speed, f_hid_interval(speed))
