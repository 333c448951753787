"""Frames grabbed from an X display's root window through shared memory (for example an Xvfb
running the host application): the ``x11`` capture plug-in.

The screen is read with `mss` (ctypes on libxcb, ``pip install mss``; imported only when this
source is opened) through its XShm backend: the X server writes the root window's pixels into
a shared-memory segment (``ShmGetImage``), so a frame costs one copy out of that segment and
one pass that turns the server's BGRX into the RGBA8 the encoder uploads. A server without
MIT-SHM (a remote display) is read with plain ``GetImage`` instead, more slowly.

- **Mode.** Frames are the root window's size (queried from the server before every grab)
  at ``fps`` refreshes per second.
- **Timing and drops**, as the emulated DisplayPort source: refresh ``i`` is due ``i`` periods
  after the clock started (`device.capture.timing.RefreshClock`); a read before it waits, and a
  read after later refreshes went by takes the newest and counts those it skipped as dropped.
- **Resize.** A root window that changes size (RandR) is a mode change: a `SourceChange` event
  is queued (`dequeue_event`, merged as V4L2 merges them), the refreshes of the old mode that
  went unread count as dropped, the clock restarts at index 0 and frames come at the new size.
- **Display lost.** A server that goes away (or a connection that breaks) gives `NoSignal`
  naming the display; the next reads reconnect after a delay that doubles from ``backoff[0]``
  to ``backoff[1]`` (a read waits out the delay, so a run loop polling on NoSignal does not
  spin), reset by a good frame. A display that comes back at another size is a mode change.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from device.capture.source import CapturedFrame, DisplayMode, FrameSource, NoSignal
from device.capture.timing import (
    CaptureStats,
    RefreshClock,
    ReopenBackoff,
    SourceChange,
    SourceChanges,
)

log = logging.getLogger(__name__)


class DisplayLost(Exception):
    """The X server did not answer: it went away, or the connection broke."""


class XScreen:
    """One connection to the root window of X display `display`, read through mss's XShm
    backend. Every failure of the server or the connection is `DisplayLost`.

    mss's own ``grab`` copies the shared segment into a new bytearray before anything can
    convert it, so a frame would be written to fresh memory twice. Where mss's XShm backend
    is in use (mss 10.2+), `grab` instead asks for the image into mss's segment
    (``ShmGetImage``) and converts it from there straight into the frame's array: one pass.
    Everything this needs of mss's internals is here; without them (another mss, a server
    without MIT-SHM, a first ShmGetImage that fails) frames come through mss's ``grab``.
    """

    def __init__(self, display: str) -> None:
        try:
            import mss
        except ImportError:
            raise RuntimeError("the x11 source needs mss: pip install mss") from None
        self.display = display
        try:
            self._sct = mss.MSS(display=display, backend="xshmgetimage")
        except TypeError:  # an mss before 10.2: no backend choice, no XShm
            raise RuntimeError("the x11 source needs mss >= 10.2 (its XShm backend): pip "
                               "install 'mss>=10.2'") from None
        except Exception as exc:  # mss raises its ScreenShotError (XError) here
            raise DisplayLost(f"cannot connect ({exc})") from None
        self._impl: Any = self._sct._impl  # the root window and its connection
        status = getattr(getattr(self._impl, "shm_status", None), "name", "UNAVAILABLE")
        self._direct = (status != "UNAVAILABLE" and hasattr(self._impl, "drawable")
                        and getattr(self._impl, "_shmseg", None) is not None
                        and getattr(self._impl, "_buf", None) is not None)
        self._direct_worked = False

    @property
    def shared_memory(self) -> bool:
        """Whether frames come through MIT-SHM (False: plain GetImage, a slower path)."""
        if self._direct:
            return True
        return getattr(getattr(self._impl, "shm_status", None), "name", "") != "UNAVAILABLE"

    def size(self) -> tuple[int, int]:
        """The root window's (width, height) now: one round trip to the server."""
        from mss.linux import xcb

        try:
            geometry = xcb.get_geometry(self._impl.conn, self._impl.root)
        except Exception as exc:  # noqa: BLE001  (libxcb on a dead socket fails in many ways)
            raise _lost(exc) from None
        return int(geometry.width), int(geometry.height)

    def grab(self, width: int, height: int) -> np.ndarray:
        """The (height, width, 4) RGBA8 pixels of the root window's top-left corner, opaque,
        in a fresh array."""
        if self._direct:
            try:
                frame = self._grab_shared(width, height)
                self._direct_worked = True
                return frame
            except Exception as exc:  # noqa: BLE001  (as in `size`)
                if self._direct_worked:
                    raise _lost(exc) from None
                self._direct = False  # never worked here: mss's own path decides
                log.info("X display %s: ShmGetImage into the segment failed (%s); using "
                         "mss's grab", self.display, exc)
        try:
            shot = self._sct.grab({"left": 0, "top": 0, "width": width, "height": height})
        except Exception as exc:  # noqa: BLE001  (as in `size`)
            raise _lost(exc) from None
        return bgrx_to_rgba(shot.raw, width, height)

    def _grab_shared(self, width: int, height: int) -> np.ndarray:
        from mss.linux import xcb
        from mss.linux.base import ALL_PLANES

        impl = self._impl
        xcb.shm_get_image(impl.conn, impl.drawable, 0, 0, width, height, ALL_PLANES,
                          xcb.ImageFormat.ZPixmap, impl._shmseg, 0)
        with memoryview(impl._buf) as segment:  # released before the segment may be closed
            return bgrx_to_rgba(segment, width, height)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # a server that is gone cannot be left cleanly
            self._sct.close()


def _lost(exc: Exception) -> DisplayLost:
    detail = str(exc).strip()
    return DisplayLost("the X server went away or the connection broke"
                       + (f" ({detail})" if detail else ""))


def bgrx_to_rgba(data: Any, width: int, height: int) -> np.ndarray:
    """RGBA8 (height, width, 4) from 32-bit BGRX pixels (an X server's ZPixmap on a
    little-endian machine), alpha 255: one pass over the pixels into a fresh array."""
    bgrx = np.frombuffer(data, np.uint8, width * height * 4).reshape(height, width, 4)
    rgba = np.empty((height, width, 4), np.uint8)
    rgba[..., 0] = bgrx[..., 2]
    rgba[..., 1] = bgrx[..., 1]
    rgba[..., 2] = bgrx[..., 0]
    rgba[..., 3] = 255
    del bgrx  # no view of `data` outlives the call (mss's segment is closed on reconnect)
    return rgba


@dataclass
class XCaptureStats(CaptureStats):
    """The emulated source's counters (frames, dropped, no_signal, source_changes), and the
    connections lost (`errors`) and made again (`reopens`, `failed_reopens`)."""

    errors: int = 0
    reopens: int = 0
    failed_reopens: int = 0


class XDisplaySource(FrameSource):
    """Grabs the root window of X display `display` (e.g. ":99") at `fps` refreshes per second.

    `realtime` False returns the next frame at once (no waiting, no drops: for benches);
    `backoff` is the first and the longest delay, in seconds, between reconnects; `connect`
    opens an `XScreen` for a display name. The first connection's failure is raised as
    RuntimeError ("X display :N: cannot grab (...)": a display that is not there is a
    mistake in the config); once connected, a lost display gives `NoSignal` until a
    reconnect works.
    """

    def __init__(self, display: str, fps: float = 30.0, *, realtime: bool = True,
                 backoff: tuple[float, float] = (0.1, 5.0),
                 connect: Callable[[str], XScreen] = XScreen) -> None:
        self._backoff = ReopenBackoff(*backoff)
        if not 1.0 <= fps <= 240.0:
            raise ValueError(f"[capture] fps = {fps:g}: the x11 source grabs at 1..240 frames "
                             "per second")
        self.display = display
        self.fps = fps
        self.realtime = realtime
        self.backoff = backoff
        self.stats = XCaptureStats()
        self._connect = connect
        self._changes = SourceChanges()
        try:
            self._screen: XScreen | None = connect(display)
            width, height = self._screen.size()
        except DisplayLost as exc:
            raise RuntimeError(f"X display {display}: cannot grab ({exc})") from None
        if not self._screen.shared_memory:
            log.warning("X display %s has no MIT-SHM: grabbing with GetImage", display)
        self.mode = DisplayMode(width, height, fps)
        self._clock = RefreshClock(self.mode.period_s)

    @classmethod
    def from_config(cls, section: Any) -> XDisplaySource:
        """The ``x11`` plug-in: ``[capture] display`` at ``fps``."""
        return cls(section.display, fps=section.fps)

    @property
    def is_open(self) -> bool:
        return self._screen is not None

    # --- source-change events, as the emulated and V4L2 sources report them -------------------

    def dequeue_event(self) -> SourceChange | None:
        """The pending source-change event, once; None when there is none."""
        return self._changes.dequeue()

    @property
    def events_pending(self) -> int:
        return self._changes.pending

    def _take_size(self, width: int, height: int, count_unread: bool = True) -> None:
        """A new root window size: a mode change, reported and clocked as the emulated one
        (`count_unread` False: the old mode's clock stopped with the display, nothing was
        missed)."""
        before = self.mode
        if self.realtime and count_unread:
            self.stats.dropped += self._clock.unread(time.monotonic())
        self.mode = DisplayMode(width, height, self.fps)
        self._clock.restart(self.mode.period_s)
        self._changes.report(self.mode)
        self.stats.source_changes += 1
        log.info("X display %s: root window %s -> %s", self.display, before, self.mode)

    # --- losing and finding the display -------------------------------------------------------

    def _lose(self, exc: BaseException) -> NoSignal:
        self.stats.errors += 1
        self._close_screen()
        wait = self._backoff.schedule()
        return NoSignal(f"X display {self.display}: {exc}; reconnecting in {wait:.2f} s")

    async def _reopen(self) -> None:
        await self._backoff.sleep()
        try:
            screen = self._connect(self.display)
            try:
                width, height = screen.size()
            except BaseException:
                screen.close()
                raise
        except DisplayLost as exc:
            self.stats.failed_reopens += 1
            wait = self._backoff.schedule()
            raise NoSignal(f"X display {self.display}: {exc}; next try in {wait:.2f} s") from None
        self._screen = screen
        self.stats.reopens += 1
        if (width, height) != (self.mode.width, self.mode.height):
            self._take_size(width, height, count_unread=False)
        else:
            self._clock.restart()  # the link is new: so is its frame clock
        log.info("X display %s: connected again at %s", self.display, self.mode)

    # --- frames -------------------------------------------------------------------------------

    async def next_frame(self) -> CapturedFrame:
        try:
            if self._screen is None:
                await self._reopen()
            assert self._screen is not None
            if self.realtime:
                delay = self._clock.due() - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            try:
                size = self._screen.size()
                if size != (self.mode.width, self.mode.height):
                    # mss sizes its shared segment to the root window it found: connect anew
                    self._close_screen()
                    self._screen = self._connect(self.display)
                    self._take_size(*self._screen.size())
                index, skipped = self._clock.take(time.monotonic() if self.realtime else None)
                pixels = self._screen.grab(self.mode.width, self.mode.height)
            except DisplayLost as exc:
                raise self._lose(exc) from None
        except NoSignal:
            self.stats.no_signal += 1
            raise
        self.stats.dropped += skipped
        self.stats.frames += 1
        self._backoff.reset()
        return CapturedFrame(pixels, index, time.monotonic())

    def _close_screen(self) -> None:
        screen, self._screen = self._screen, None
        if screen is not None:
            screen.close()

    def close(self) -> None:
        self._close_screen()
