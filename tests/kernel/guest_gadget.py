"""In the guest: the composite gadget on real configfs, bound to dummy_hcd, seen from the host
side of the same kernel (run by tests/kernel/in_guest.py).

``python -m firmware setup`` (what the image's gadget unit runs) builds the gadget; the host
side's usbhid and hid-generic turn its HID functions into evdev devices and cdc_ncm its NCM
function into a network interface. Reports the device writes to /dev/hidgN are read back as
evdev events (struct input_event, include/uapi/linux/input.h); LED reports the host writes
(EV_LED on the keyboard's event node, which hid-input sends as an output report) are read on
the device's /dev/hidg0. The NCM link is measured with its two ends in separate network
namespaces, so packets cross the USB link rather than the loopback.
"""

from __future__ import annotations

import array
import contextlib
import fcntl
import glob
import io
import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from device.hid.descriptors import ABS_MOUSE, KEYBOARD
from device.hid.gadget import HidGadgetWriter, open_node
from device.hid.reports import AbsMouseReport, KeyboardReport
from firmware.cli import main as firmware_main

EVENT = struct.Struct("llHHi")  # struct input_event on a 64-bit kernel: timeval, type, code, value
EV_SYN, EV_KEY, EV_ABS, EV_LED = 0, 1, 3, 0x11
LED_NUML, LED_CAPSL = 0, 1
ABS_X, ABS_Y = 0, 1
#: HID keyboard usages and the Linux key codes hid-input maps them to
#: (drivers/hid/hid-input.c, hid_keyboard[]): a..e, Enter, Space, Right/Left/Down/Up.
USAGE_TO_KEY = {0x04: 30, 0x05: 48, 0x06: 46, 0x07: 32, 0x08: 18, 0x28: 28, 0x2C: 57,
                0x4F: 106, 0x50: 105, 0x51: 108, 0x52: 103}
CONFIGFS = "/sys/kernel/config/usb_gadget"


def eviocgname(fd: int) -> str:
    """EVIOCGNAME(256): _IOC(_IOC_READ, 'E', 0x06, 256)."""
    buf = array.array("B", bytes(256))
    fcntl.ioctl(fd, (2 << 30) | (256 << 16) | (ord("E") << 8) | 0x06, buf, True)
    return buf.tobytes().split(b"\0", 1)[0].decode(errors="replace")


def input_devices() -> dict[str, str]:
    """evdev node -> device name, for every input device of the gadget (its manufacturer and
    product strings, as usbhid names it)."""
    found = {}
    for node in sorted(glob.glob("/dev/input/event*")):
        try:
            fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
        except OSError:  # gone between the listing and the open (a teardown in progress)
            continue
        try:
            name = eviocgname(fd)
        except OSError:
            continue
        finally:
            os.close(fd)
        if name.startswith("pinfactory"):
            found[node] = name
    return found


def collect(fds: dict[str, int], into: dict[str, list], kind: int, quiet_s: float) -> None:
    """Read what every node has now (evdev's per-client buffer holds a few dozen events:
    read as they come, or the oldest are dropped with SYN_DROPPED)."""
    for node, fd in fds.items():
        into.setdefault(node, []).extend(e for e in read_events(fd, quiet_s) if e[0] == kind)


def wait_for(predicate, limit_s: float, what: str) -> Any:
    start = time.monotonic()
    while time.monotonic() - start < limit_s:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {limit_s} s")


def read_events(fd: int, quiet_s: float = 0.5, limit_s: float = 10.0) -> list[tuple[int, int, int]]:
    """(type, code, value) of every event until none came for `quiet_s`."""
    events: list[tuple[int, int, int]] = []
    start = time.monotonic()
    while time.monotonic() - start < limit_s:
        if not select.select([fd], [], [], quiet_s)[0]:
            break
        data = os.read(fd, EVENT.size * 64)
        for i in range(0, len(data), EVENT.size):
            _, _, etype, code, value = EVENT.unpack_from(data, i)
            if etype != EV_SYN:
                events.append((etype, code, value))
    return events


def firmware(action: str, config: Path) -> subprocess.CompletedProcess:
    """`python -m firmware ACTION --config CONFIG`, the command the gadget unit runs, called in
    this process (its `main`, as `python -m firmware` calls it: a Python start costs seconds
    under TCG)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = firmware_main([action, "--config", str(config)])
    return subprocess.CompletedProcess([action], rc, out.getvalue(), err.getvalue())


def net_by_driver(driver: str) -> list[str]:
    return [Path(p).parent.parent.name for p in glob.glob("/sys/class/net/*/device/driver")
            if os.path.basename(os.path.realpath(p)) == driver]


def gadget_net() -> list[str]:
    """Interfaces of the gadget's NCM function (no device/driver link: u_ether's netdev)."""
    host_side = set(net_by_driver("cdc_ncm"))
    return sorted(Path(p).name for p in glob.glob("/sys/class/net/usb*")
                  if Path(p).name not in host_side)


def sh(*argv: str) -> str:
    return subprocess.run(argv, check=True, capture_output=True, text=True).stdout


def measure_ncm(results: dict[str, Any]) -> None:
    """Addresses on both ends, the device end in its own namespace; a TCP echo round trip."""
    device_if = wait_for(gadget_net, 10, "the gadget's usb0")[0]
    host_if = wait_for(lambda: net_by_driver("cdc_ncm"), 10, "the host's cdc_ncm interface")[0]
    results["ncm_interfaces"] = [device_if, host_if]
    sh("ip", "netns", "add", "pfdev")
    sh("ip", "link", "set", device_if, "netns", "pfdev")
    sh("ip", "-n", "pfdev", "addr", "add", "192.168.7.2/24", "dev", device_if)
    sh("ip", "-n", "pfdev", "link", "set", device_if, "up")
    sh("ip", "addr", "add", "192.168.7.1/24", "dev", host_if)
    sh("ip", "link", "set", host_if, "up")
    server = socket.create_server(("192.168.7.1", 7700))
    echo = (
        "import socket,time,statistics,json,sys\n"
        "s=socket.create_connection(('192.168.7.1',7700),timeout=10)\n"
        "s.setsockopt(socket.IPPROTO_TCP,socket.TCP_NODELAY,1)\n"
        "r=[]\n"
        "for i in range(200):\n"
        "    t=time.perf_counter(); s.sendall(b'x'*64); d=b''\n"
        "    while len(d)<64: d+=s.recv(64)\n"
        "    r.append(time.perf_counter()-t)\n"
        "print(json.dumps(r))\n")
    client = subprocess.Popen(["ip", "netns", "exec", "pfdev", sys.executable, "-c", echo],
                              stdout=subprocess.PIPE, text=True)
    server.settimeout(60)
    conn, peer = server.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    results["ncm_peer"] = peer[0]
    while data := conn.recv(64):
        conn.sendall(data)
    rtts = [float(x) for x in client.communicate(timeout=60)[0].strip()[1:-1].split(",")]
    conn.close()
    server.close()
    results["ncm_rtt_ms_median"] = statistics.median(rtts) * 1000
    results["ncm_round_trips"] = len(rtts)


def check(results: dict[str, Any]) -> None:
    """Set up, use, tear down, rebind and change the gadget; record what the host side saw."""
    config = Path(tempfile.gettempdir(), "gadget-device.toml")
    config.write_text('[gadget]\nname = "pinfactory"\nserial = "kerneltest0001"\n')
    done = firmware("setup", config)
    results["setup"] = [done.returncode, done.stdout.strip(), done.stderr.strip()]
    if done.returncode != 0:
        return
    results["udc_bound"] = Path(f"{CONFIGFS}/pinfactory/UDC").read_text().strip()
    inputs = wait_for(lambda: (d := input_devices()) and len(d) >= 3 and d, 20,
                      "three HID input devices on the host side")
    results["input_devices"] = sorted(inputs.values())

    keyboard_node = next(n for n, name in inputs.items() if "Keyboard" in name
                         or name.endswith("pinfactory edge device"))
    by_name = sorted(inputs)
    results["evdev_nodes"] = by_name
    # keys: each tap a down and an up, the host's key codes in order
    fds = {node: os.open(node, os.O_RDWR | os.O_NONBLOCK) for node in inputs}
    for fd in fds.values():
        read_events(fd, 0.1)
    keyboard = HidGadgetWriter(KEYBOARD, open_node("/dev/hidg0", read=True), retries=50,
                               backoff_s=0.002)
    usages = list(USAGE_TO_KEY)
    key_events: dict[str, list] = {}
    for usage in usages:
        keyboard.send(KeyboardReport(keys=(usage,)))
        collect(fds, key_events, EV_KEY, 0.05)
        keyboard.send(KeyboardReport())
        collect(fds, key_events, EV_KEY, 0.05)
    collect(fds, key_events, EV_KEY, 0.3)
    node, seen = max(key_events.items(), key=lambda kv: len(kv[1]))
    keyboard_node = node
    results["hid_key_reports_sent"] = 2 * len(usages)
    results["hid_key_writer_sent"] = keyboard.stats.sent
    results["evdev_key_events"] = seen
    results["expected_key_events"] = [(EV_KEY, USAGE_TO_KEY[u], v) for u in usages
                                      for v in (1, 0)]

    # the absolute pointer: logical coordinates arrive as ABS_X/ABS_Y values
    pointer = HidGadgetWriter(ABS_MOUSE, open_node("/dev/hidg1"), retries=50, backoff_s=0.002)
    points = [(0, 0), (32767, 32767), (16384, 8192), (1234, 30000), (32767, 0)]
    abs_events: dict[str, list] = {}
    for x, y in points:
        pointer.send(AbsMouseReport(x=x, y=y))
        collect(fds, abs_events, EV_ABS, 0.05)
    collect(fds, abs_events, EV_ABS, 0.3)
    _, abs_seen = max(abs_events.items(), key=lambda kv: len(kv[1]))
    results["abs_points_sent"] = points
    results["evdev_abs_events"] = abs_seen

    # LEDs: the host writes EV_LED many times (more than f_hid's OUT queue, qlen 4 by
    # default); the device reads them and the host's writes never block
    kfd = fds[keyboard_node]
    t0 = time.monotonic()
    for i in range(40):
        state = i % 2
        os.write(kfd, EVENT.pack(0, 0, EV_LED, LED_CAPSL, state) + EVENT.pack(0, 0, EV_SYN, 0, 0))
        time.sleep(0.01)
        keyboard.drain_out() if hasattr(keyboard, "drain_out") else None
    os.write(kfd, EVENT.pack(0, 0, EV_LED, LED_NUML, 1) + EVENT.pack(0, 0, EV_SYN, 0, 0))
    results["led_writes_s"] = time.monotonic() - t0
    leds = wait_for(lambda: (lambda s: s is not None and s.num_lock and s)(
        keyboard.drain_out() if hasattr(keyboard, "drain_out") else keyboard.leds), 5,
        "the host's LED report on the device")
    results["leds_read"] = [leds.num_lock, leds.caps_lock]
    keyboard.close()
    pointer.close()
    for fd in fds.values():
        os.close(fd)

    measure_ncm(results)

    # teardown: nothing left in configfs, the host's devices gone
    done = firmware("teardown", config)
    results["teardown"] = [done.returncode, done.stderr.strip()]
    results["configfs_after_teardown"] = os.listdir(CONFIGFS)
    wait_for(lambda: len(input_devices()) == 0, 10, "host devices gone after teardown")
    # a changed config: two HID functions and NCM, then rebind
    config.write_text('[gadget]\nname = "pinfactory"\nserial = "kerneltest0002"\n'
                      'functions = ["keyboard", "abs-mouse", "ncm"]\n')
    done = firmware("setup", config)
    results["setup_changed"] = [done.returncode, done.stderr.strip()]
    inputs = wait_for(lambda: (d := input_devices()) and len(d) >= 2 and d, 20,
                      "two HID devices after the change")
    time.sleep(0.5)
    results["input_devices_changed"] = sorted(input_devices().values())
    done = firmware("rebind", config)
    results["rebind"] = [done.returncode, done.stderr.strip()]
    wait_for(lambda: len(input_devices()) >= 2, 20, "devices back after rebind")
    results["input_devices_rebound"] = sorted(input_devices().values())
    results["functions_changed"] = sorted(os.listdir(f"{CONFIGFS}/pinfactory/functions"))
    done = firmware("teardown", config)
    results["teardown_changed"] = [done.returncode, done.stderr.strip()]
