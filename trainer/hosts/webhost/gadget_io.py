"""What every host environment shares on the device's side of the host: the gadget's writers
and the screen grab.

:class:`GadgetWriters` opens one :class:`device.hid.gadget.HidGadgetWriter` per HID function
on the nodes of a :class:`~trainer.hosts.webhost.hid_driver.HostHidDriver` (the deployment
path: the same writer a device uses on ``/dev/hidgN``), sends reports built by the device's
builders and counts them, so a caller can wait until the driver injected them all.
:func:`grab_region` grabs part of the X screen through ``mss`` (XShm). BrowserEnv and
FilesEnv both use them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE
from device.hid.gadget import HidGadgetWriter, SendResult, open_node
from device.hid.host import EmulatedHost
from trainer.hosts.webhost.hid_driver import HostHidDriver


def grab_region(sct: Any, left: int, top: int, width: int, height: int) -> np.ndarray:
    """An (height, width, 4) RGBA uint8 grab of a screen region through ``mss``."""
    shot = sct.grab({"left": left, "top": top, "width": width, "height": height})
    bgra = np.frombuffer(shot.bgra, dtype=np.uint8).reshape(height, width, 4)
    rgba = bgra[..., [2, 1, 0, 3]].copy()
    rgba[..., 3] = 255
    return rgba


def open_screen(display: str) -> Any:
    """An ``mss`` screen grabber on X ``display``."""
    import mss

    return mss.MSS(display=display) if hasattr(mss, "MSS") else mss.mss(display=display)


class GadgetWriters:
    """The gadget's three functions, written as a device writes them, on ``driver``'s nodes
    (a screen of ``screen`` pixels, for counting what the reports do)."""

    def __init__(self, driver: HostHidDriver, screen: tuple[int, int]) -> None:
        self.screen = screen
        self.writers: dict[str, HidGadgetWriter] = {}
        for function in (KEYBOARD, ABS_MOUSE, REL_MOUSE):
            self.writers[function.name] = HidGadgetWriter(
                function, open_node(driver.path(function), read=True))
        self.sent = driver.delivered  # the driver's count once all sent so far is delivered

    def send(self, reports: list[Any]) -> tuple[int, int]:
        """Write ``reports`` in order; (mouse-ups, key-ups) they make. RuntimeError when a
        report cannot be written."""
        scratch = EmulatedHost(*self.screen)
        for r in reports:
            result = self.writers[r.function.name].send(r)
            if result is not SendResult.SENT:
                raise RuntimeError(f"{r.function.name} report not delivered ({result.value})")
            scratch.apply(r)
        self.sent += len(reports)
        ups = sum(1 for e in scratch.events if e.kind == "button_up")
        keyups = sum(1 for e in scratch.events if e.kind == "key_up")
        return ups, keyups

    def close(self) -> None:
        """Close every writer (idempotent)."""
        for w in self.writers.values():
            try:
                w.close()
            except OSError:
                pass
        self.writers = {}
