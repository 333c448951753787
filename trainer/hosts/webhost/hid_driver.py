"""The host's USB HID driver: the gadget's reports, decoded as Linux does, injected through XTest.

What reaches the application is only what the device's gadget writes. The driver reads whole
reports from the emulated gadget endpoints (:class:`device.hid.emulated.EmulatedGadgetEndpoint`,
the host's interrupt-IN poll), decodes and tracks them with the emulated host
(:class:`device.hid.host.EmulatedHost`: pressed keys and buttons, the cursor, rollover), and
turns each edge into what the Linux HID input layer and the X server make of it:

- keyboard usages (HID Usage Tables, page 0x07) to Linux key codes with the kernel's
  ``hid_keyboard[]`` table (drivers/hid/hid-input.c), then to X key codes by the evdev offset
  of 8 (X keycode = Linux code + 8); modifier bits 0..7 are usages 0xE0..0xE7 (LeftControl,
  LeftShift, LeftAlt, LeftGUI, RightControl, RightShift, RightAlt, RightGUI);
- key repeat as the kernel's input core does it (``REP_DELAY`` 250 ms, ``REP_PERIOD`` 33 ms):
  the last key pressed repeats while held, for keys the X server marks repeating (not the
  modifiers or locks). X drops the kernel's repeat events (its evdev and libinput drivers
  discard value 2) and repeats in the server, which its clients see as release + press
  pairs; the driver injects exactly those pairs at the kernel's timing and switches the X
  server's own autorepeat off, so nothing repeats twice;
- the absolute axes 0..32767 scaled onto the screen (``round(v * (size - 1) / 32767)``),
  relative motion added and clamped at the edges (flat acceleration, 1:1), buttons 1/2/3 to
  BTN_LEFT/BTN_RIGHT/BTN_MIDDLE, which X numbers 1/3/2, the wheel as X buttons 4 (up) and
  5 (down), one press and release per detent;
- the keyboard's LED OUT report sent back to the device whenever X's lock indicators change
  (Caps Lock after the Caps Lock key), on the path the device reads its LEDs from.

Nothing in the policy or the device calls X; only this driver does.
"""

from __future__ import annotations

import os
import select
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE, HidFunction
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.host import EmulatedHost
from device.hid.reports import AbsMouseReport, KeyboardLeds, KeyboardReport, RelMouseReport

# drivers/hid/hid-input.c, hid_keyboard[]: usage 0x00..0x65 of the Keyboard page -> Linux code.
HID_KEYBOARD_TO_LINUX: tuple[int, ...] = (
    0, 0, 0, 0, 30, 48, 46, 32, 18, 33, 34, 35, 23, 36, 37, 38,
    50, 49, 24, 25, 16, 19, 31, 20, 22, 47, 17, 45, 21, 44, 2, 3,
    4, 5, 6, 7, 8, 9, 10, 11, 28, 1, 14, 15, 57, 12, 13, 26,
    27, 43, 43, 39, 40, 41, 51, 52, 53, 58, 59, 60, 61, 62, 63, 64,
    65, 66, 67, 68, 87, 88, 99, 70, 119, 110, 102, 104, 111, 107, 109, 106,
    105, 108, 103, 69, 98, 55, 74, 78, 96, 79, 80, 81, 75, 76, 77, 71,
    72, 73, 82, 83, 86, 127,
)
# ... and 0xE0..0xE7: KEY_LEFTCTRL, LEFTSHIFT, LEFTALT, LEFTMETA, RIGHTCTRL, RIGHTSHIFT,
# RIGHTALT, RIGHTMETA.
HID_MODIFIERS_TO_LINUX: tuple[int, ...] = (29, 42, 56, 125, 97, 54, 100, 126)
EVDEV_OFFSET = 8  # X keycode = Linux key code + 8 (the evdev keycodes XKB uses)
REPEAT_DELAY_S = 0.250  # the kernel's default REP_DELAY
REPEAT_PERIOD_S = 0.033  # the kernel's default REP_PERIOD
# HID buttons 1, 2, 3 = BTN_LEFT, BTN_RIGHT, BTN_MIDDLE = X buttons 1, 3, 2
X_BUTTON = {1: 1, 2: 3, 3: 2}
X_WHEEL_UP, X_WHEEL_DOWN = 4, 5
FUNCTIONS = (KEYBOARD, ABS_MOUSE, REL_MOUSE)


def linux_keycode(usage: int) -> int | None:
    """The Linux key code the kernel reports for a Keyboard-page usage (None: not mapped)."""
    if 0xE0 <= usage <= 0xE7:
        return HID_MODIFIERS_TO_LINUX[usage - 0xE0]
    if 0 <= usage < len(HID_KEYBOARD_TO_LINUX):
        return HID_KEYBOARD_TO_LINUX[usage] or None
    return None


def x_keycode(usage: int) -> int | None:
    """The X key code a Keyboard-page usage arrives as (Linux code + 8), or None."""
    code = linux_keycode(usage)
    return None if code is None else code + EVDEV_OFFSET


class XTestHost(EmulatedHost):
    """The emulated host's state, with every edge also injected into an X display (XTest).

    ``dpy`` is a python-xlib Display used only by the thread that feeds this host.
    """

    def __init__(self, dpy: Any, on_leds: Callable[[KeyboardLeds], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        from Xlib.ext import xtest  # noqa: F401 - fails early without the extension module

        screen = dpy.screen()
        super().__init__(width=screen.width_in_pixels, height=screen.height_in_pixels)
        self.dpy = dpy
        self.root = screen.root
        self.clock = clock
        self.on_leds = on_leds
        pointer = self.root.query_pointer()
        self.x, self.y = pointer.root_x, pointer.root_y
        control = dpy.get_keyboard_control()
        self._repeats = bytes(control.auto_repeats)  # X's per-key repeat bits
        self.leds = self._x_leds()
        self.injected = 0
        self._repeat_usage: int | None = None
        self._repeat_next = 0.0

    def apply(self, report: KeyboardReport | AbsMouseReport | RelMouseReport) -> None:
        mark, pos = len(self.events), (self.x, self.y)
        super().apply(report)
        self._inject(mark, pos)

    def release_all(self) -> None:
        mark, pos = len(self.events), (self.x, self.y)
        super().release_all()
        self._inject(mark, pos)

    def _inject(self, mark: int, pos: tuple[int, int]) -> None:
        from Xlib import X
        from Xlib.ext import xtest

        now = self.clock()
        if (self.x, self.y) != pos:
            xtest.fake_input(self.dpy, X.MotionNotify, x=self.x, y=self.y, root=self.root)
            self.injected += 1
        keyboard = False
        # hid-input reports a boot keyboard's fields in descriptor order: the modifier bits,
        # then the key array, so Shift is down before the key it shifts
        edges = sorted(self.events[mark:], key=lambda e: not (e.kind.startswith("key_")
                                                             and e.code >= 0xE0))
        for e in edges:
            if e.kind in ("key_down", "key_up"):
                keyboard = True
                code = x_keycode(e.code)
                if code is None:
                    continue  # the kernel has no key code for it: nothing reaches X
                down = e.kind == "key_down"
                xtest.fake_input(self.dpy, X.KeyPress if down else X.KeyRelease, code)
                if down and e.code < 0xE0 and self._x_repeats(code):
                    self._repeat_usage, self._repeat_next = e.code, now + REPEAT_DELAY_S
                elif not down and e.code == self._repeat_usage:
                    self._repeat_usage = None
            elif e.kind in ("button_down", "button_up"):
                button = X_BUTTON.get(e.code)
                if button is not None:
                    kind = X.ButtonPress if e.kind == "button_down" else X.ButtonRelease
                    xtest.fake_input(self.dpy, kind, button)
            elif e.kind == "scroll":
                button = X_WHEEL_UP if e.code > 0 else X_WHEEL_DOWN
                for _ in range(abs(e.code)):
                    xtest.fake_input(self.dpy, X.ButtonPress, button)
                    xtest.fake_input(self.dpy, X.ButtonRelease, button)
            self.injected += 1
        del self.events[:]  # injected; keep the list from growing over a long run
        self.dpy.sync()
        if keyboard:
            self._check_leds()

    def tick(self) -> float | None:
        """Send the key repeats that are due; seconds until the next one (None: none held)."""
        from Xlib import X
        from Xlib.ext import xtest

        if self._repeat_usage is None:
            return None
        now = self.clock()
        code = x_keycode(self._repeat_usage)
        sent = False
        while now >= self._repeat_next:
            # X ignores a second press of a key that is down, and its own repeat reaches
            # clients as release + press; so does this one
            xtest.fake_input(self.dpy, X.KeyRelease, code)
            xtest.fake_input(self.dpy, X.KeyPress, code)
            self._repeat_next += REPEAT_PERIOD_S
            sent = True
        if sent:
            self.dpy.sync()
        return self._repeat_next - now

    def _x_repeats(self, code: int) -> bool:
        return bool(self._repeats[code // 8] >> (code % 8) & 1)

    def _x_leds(self) -> KeyboardLeds:
        from Xlib import X

        mask = self.root.query_pointer().mask
        return KeyboardLeds(num_lock=bool(mask & X.Mod2Mask), caps_lock=bool(mask & X.LockMask))

    def _check_leds(self) -> None:
        leds = self._x_leds()
        if leds != self.leds:
            self.leds = leds
            if self.on_leds is not None:
                self.on_leds(leds)


class HostHidDriver:
    """The gadget's three HID functions as the host sees them, delivered to X ``display``.

    Creates one emulated endpoint per function in ``directory`` (a fresh temporary one by
    default): ``hidg0`` keyboard (a pseudo-terminal, so the LED OUT report goes back), ``hidg1``
    absolute mouse, ``hidg2`` relative mouse (FIFOs). :meth:`start` runs the host's poll loop
    in a thread; :meth:`wait_delivered` waits until reports written so far reached X.
    """

    def __init__(self, display: str, directory: str | os.PathLike[str] | None = None) -> None:
        from Xlib import X
        from Xlib import display as xdisplay
        from Xlib.error import DisplayError

        try:
            self.dpy = xdisplay.Display(display)
        except DisplayError as exc:
            raise RuntimeError(f"no X server on display {display} ({exc})") from None
        if not self.dpy.has_extension("XTEST"):
            self.dpy.close()
            raise RuntimeError(f"X display {display} lacks the XTEST extension")
        self.display = display
        self._own_dir = directory is None
        self.directory = Path(tempfile.mkdtemp(prefix="pinfactory-hidg-") if directory is None
                              else directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        # the kernel does the repeating; X's own autorepeat would repeat a second time
        self.dpy.change_keyboard_control(auto_repeat_mode=X.AutoRepeatModeOff)
        self.delivered = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.host = XTestHost(self.dpy, on_leds=self._send_leds)
        self.endpoints: dict[str, EmulatedGadgetEndpoint] = {}
        try:
            for i, function in enumerate(FUNCTIONS):
                self.endpoints[function.name] = EmulatedGadgetEndpoint(
                    self.directory / f"hidg{i}", function, self.host,
                    out_reports=function.output_report_length > 0)
        except BaseException:
            self.close()
            raise

    @property
    def paths(self) -> dict[str, str]:
        """Function name -> the node the device writes (its ``/dev/hidgN`` stand-in)."""
        return {name: str(ep.path) for name, ep in self.endpoints.items()}

    def path(self, function: HidFunction) -> Path:
        return self.endpoints[function.name].path

    def _send_leds(self, leds: KeyboardLeds) -> None:
        self.endpoints[KEYBOARD.name].send_output(leds.to_bytes())

    def pump(self, timeout_s: float = 0.0) -> int:
        """Wait up to ``timeout_s`` for reports, apply all that arrived and the repeats that
        are due; returns how many reports were applied."""
        due = self.host.tick()
        if due is not None:
            timeout_s = min(timeout_s, max(due, 0.0))
        fds = {ep.fileno(): ep for ep in self.endpoints.values() if ep.plugged}
        ready = select.select(list(fds), [], [], timeout_s)[0]
        n = sum(fds[fd].poll() for fd in ready)
        if n:
            with self._cond:
                self.delivered += n
                self._cond.notify_all()
        self.host.tick()
        return n

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                self.pump(0.05)
        except BaseException as exc:  # noqa: BLE001 - reported to the waiting side
            self.error = exc
            with self._cond:
                self._cond.notify_all()

    def start(self) -> HostHidDriver:
        """Run the poll loop in a background thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="host-hid", daemon=True)
            self._thread.start()
        return self

    def wait_delivered(self, count: int, timeout_s: float = 2.0) -> None:
        """Block until ``count`` reports in all have been injected; RuntimeError on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.delivered < count:
                if self.error is not None:
                    raise RuntimeError(f"host HID driver stopped: {self.error}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"host HID driver: {self.delivered} of {count} reports "
                                       f"delivered within {timeout_s:g} s")
                self._cond.wait(left)

    def close(self) -> None:
        """Stop the loop, release everything on the host, remove the nodes (idempotent)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2)
        for ep in self.endpoints.values():
            try:
                ep.unplug()
            except Exception:  # noqa: BLE001 - X may be gone already; remove the node anyway
                pass
            ep.close()
        self.endpoints = {}
        if self.dpy is not None:
            try:
                self.dpy.close()
            except Exception:  # noqa: BLE001
                pass
            self.dpy = None
        if self._own_dir:
            for p in self.directory.glob("*"):
                p.unlink(missing_ok=True)
            self.directory.rmdir()

    def __enter__(self) -> HostHidDriver:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
