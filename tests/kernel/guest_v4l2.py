"""In the guest: the V4L2 source against vivid's HDMI input (run by tests/kernel/in_guest.py).

vivid is driven through its own controls, as ``v4l2-ctl`` sets them
(drivers/media/test-drivers/vivid/vivid-ctrls.c): ``dv_timings_signal_mode`` (0 the current
timings, 1 no signal, 2 no lock, 3 out of range, 4 the timings of the ``dv_timings`` menu),
each change queueing a source-change event (vivid_send_source_change), and
``percentage_of_dropped_buffers`` (100: no buffer is ever filled, a stalled stream). The node
vanishes and comes back by unbinding and binding the vivid platform device.
"""

from __future__ import annotations

import asyncio
import os
import re
import subprocess
import time
from typing import Any

from device.capture.source import NoSignal
from device.capture.v4l2 import DEVICE_EDID, LinuxpyDevice, V4L2Source

NODE = "/dev/video0"
VIVID_DRIVER = "/sys/bus/platform/drivers/vivid"
VIVID_DEVICE = "vivid.0"


def ctl(**controls: int) -> None:
    """Set vivid controls on the capture node."""
    spec = ",".join(f"{k}={v}" for k, v in controls.items())
    subprocess.run(["v4l2-ctl", "-d", NODE, "-c", spec], check=True, capture_output=True)


def dv_timings_menu() -> dict[str, int]:
    """vivid's ``dv_timings`` menu: name (e.g. "1920x1080p60") -> index."""
    out = subprocess.run(["v4l2-ctl", "-d", NODE, "-L"], capture_output=True, text=True).stdout
    menu, inside = {}, False
    for line in out.splitlines():
        if re.match(r"\s+dv_timings 0x", line):
            inside = True
            continue
        if inside:
            m = re.match(r"\s+(\d+): (\S+)", line)
            if not m:
                break
            menu[m[2]] = int(m[1])
    return menu


async def frame_within(src: V4L2Source, limit_s: float) -> tuple[Any, float]:
    """The first frame `src` gives within `limit_s` (NoSignal retried), and the time taken."""
    start = time.monotonic()
    while True:
        try:
            return await src.next_frame(), time.monotonic() - start
        except NoSignal:
            if time.monotonic() - start > limit_s:
                raise


async def no_signal_within(src: V4L2Source, limit_s: float) -> float:
    """Seconds until `src` reports NoSignal (frames before it are read and dropped)."""
    start = time.monotonic()
    while time.monotonic() - start < limit_s:
        try:
            await src.next_frame()
        except NoSignal:
            return time.monotonic() - start
    raise AssertionError(f"no NoSignal within {limit_s} s")


async def check(results: dict[str, Any]) -> None:
    """Run every V4L2 scenario, recording what was measured in `results`."""
    ctl(dv_timings_signal_mode=0, percentage_of_dropped_buffers=0)
    src = V4L2Source(NODE, backoff=(0.05, 0.5))
    probe = LinuxpyDevice(NODE)
    probe.open()
    results["edid_held"] = probe.get_edid() == DEVICE_EDID
    probe.close()
    results["edid_loads_first_open"] = src.stats.edid_loads
    results["mode"] = [src.mode.width, src.mode.height, round(src.mode.refresh_hz, 3)]
    first, _ = await frame_within(src, 10)
    results["frame_shape"] = list(first.pixels.shape)
    results["frame_mean"] = float(first.pixels.mean())

    # frames per second at the host's mode, vivid pacing itself
    count, start = 0, time.monotonic()
    while time.monotonic() - start < 3.0:
        await src.next_frame()
        count += 1
    results["fps_720p60_rgb24"] = count / (time.monotonic() - start)
    results["dropped_while_reading"] = src.stats.dropped
    # a reader that fell behind gets the newest frame, not the oldest queued one
    await asyncio.sleep(0.5)
    before = src.stats.dropped
    await src.next_frame()
    results["skipped_after_pause"] = src.stats.dropped - before

    # a restarted runtime: the receiver already holds the EDID, no hot-plug pulse
    src.close()
    src = V4L2Source(NODE, backoff=(0.05, 0.5))
    results["edid_loads_second_source"] = src.stats.edid_loads

    # signal lost and restored 20 times
    lost, back = [], []
    for _ in range(20):
        t0 = time.monotonic()
        ctl(dv_timings_signal_mode=1)
        await no_signal_within(src, 10)
        lost.append(time.monotonic() - t0)
        t0 = time.monotonic()
        ctl(dv_timings_signal_mode=0)
        await frame_within(src, 10)
        back.append(time.monotonic() - t0)
    results["signal_loss_to_nosignal_s"] = lost
    results["signal_return_to_frame_s"] = back

    # a stalled stream (no buffer filled, no event): NoSignal within stall_s, never a hang
    await frame_within(src, 10)
    ctl(percentage_of_dropped_buffers=100)
    results["stall_to_nosignal_s"] = await no_signal_within(src, 10)
    results["stalls"] = src.stats.stalls
    # an unplug during the stall: the event wakes the waiting read at once
    waiting = asyncio.ensure_future(src.next_frame())
    await asyncio.sleep(0.2)
    t0 = time.monotonic()
    ctl(dv_timings_signal_mode=1)
    try:
        await asyncio.wait_for(waiting, 10)
        results["unplug_during_stall"] = "frame"
    except NoSignal as exc:
        results["unplug_during_stall"] = str(exc)
    results["unplug_during_stall_s"] = time.monotonic() - t0
    ctl(percentage_of_dropped_buffers=0, dv_timings_signal_mode=0)
    await frame_within(src, 10)

    # a mode change: the host switches to another timing
    menu = dv_timings_menu()
    target = next((name for name in ("1920x1080p60", "1024x768p60", "640x480p59")
                   if name in menu), None)
    results["mode_change_target"] = target
    if target is not None:
        changes_before = src.stats.source_changes
        t0 = time.monotonic()
        ctl(dv_timings=menu[target], dv_timings_signal_mode=4)
        shape = None
        while time.monotonic() - t0 < 15:
            try:
                frame = await src.next_frame()
            except NoSignal:
                continue
            if frame.pixels.shape[:2] != tuple(first.pixels.shape[:2]):
                shape = list(frame.pixels.shape)
                break
        results["mode_change_s"] = time.monotonic() - t0
        results["mode_change_shape"] = shape
        results["mode_change_mode"] = [src.mode.width, src.mode.height,
                                       round(src.mode.refresh_hz, 3)]
        results["mode_change_events"] = src.stats.source_changes - changes_before
        ctl(dv_timings_signal_mode=0)
        await frame_within(src, 15)

    # the device node vanishes (driver unbound) and comes back
    errors_before = src.stats.errors
    t0 = time.monotonic()
    with open(f"{VIVID_DRIVER}/unbind", "w") as f:
        f.write(VIVID_DEVICE)
    results["vanish_to_nosignal_s"] = await no_signal_within(src, 10)
    results["vanish_errors"] = src.stats.errors - errors_before
    results["node_gone"] = not os.path.exists(NODE)
    with open(f"{VIVID_DRIVER}/bind", "w") as f:
        f.write(VIVID_DEVICE)
    t0 = time.monotonic()
    frame, _ = await frame_within(src, 20)
    results["rebind_to_frame_s"] = time.monotonic() - t0
    results["rebind_frame_shape"] = list(frame.pixels.shape)
    results["stats"] = vars(src.stats)
    rgb_frame = frame.pixels
    src.close()
    await check_uyvy(results, rgb_frame)


async def check_uyvy(results: dict[str, Any], rgb_frame: Any) -> None:
    """UYVY capture (what a TC358743 sends on two lanes): the frame rate, and its colours,
    decoded as the format's colorimetry fields say, against vivid's own RGB24 picture."""
    import numpy as np

    from device.capture.colour import Encoding, decode_uyvy
    from device.capture.source import UYVYFrame

    src = V4L2Source(NODE, backoff=(0.05, 0.5), pixel_format="UYVY")
    frame, _ = await frame_within(src, 10)
    results["uyvy_frame"] = [type(frame).__name__, list(frame.uyvy.shape)
                             if isinstance(frame, UYVYFrame) else None]
    fmt = src._fmt
    results["uyvy_colorimetry"] = [fmt.colorspace, fmt.ycbcr_enc, fmt.quantization]
    results["uyvy_encoding"] = [frame.encoding.matrix, frame.encoding.full_range]
    count, start = 0, time.monotonic()
    while time.monotonic() - start < 3.0:
        await src.next_frame()
        count += 1
    results["fps_720p60_uyvy"] = count / (time.monotonic() - start)
    # vivid's colour bars, below its text overlay: the decoded UYVY against the RGB24 capture,
    # with the format's encoding and with a wrong one (full-range BT.601)
    rows = slice(rgb_frame.shape[0] // 2, rgb_frame.shape[0] // 2 + 64)
    want = rgb_frame[rows].astype(int)
    right = decode_uyvy(frame.uyvy, frame.encoding)[rows].astype(int)
    wrong = decode_uyvy(frame.uyvy, Encoding("bt601", True))[rows].astype(int)
    results["uyvy_vs_rgb_mean_abs"] = float(np.abs(right - want).mean())
    results["uyvy_wrong_encoding_mean_abs"] = float(np.abs(wrong - want).mean())
    src.close()
