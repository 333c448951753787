"""Writing reports to a ``/dev/hidgN`` node without ever blocking the control loop.

The node is opened non-blocking. ``EAGAIN`` means the host has not polled the interrupt
endpoint since the last report; the writer retries a bounded number of times with a short
backoff and then counts the report as dropped. ``ESHUTDOWN`` (what f_hid returns once the
host has gone), ``EPIPE``, ``ENODEV`` and ``ENXIO`` mean unplugged: the writer closes the node,
moves to :attr:`LinkState.DISCONNECTED` and tells the listener; later sends try to reopen at
most once per ``reopen_interval_s``. :meth:`HidGadgetWriter.release_all` (and close) sends the
release report of whatever is held.

A function with an OUT report (the keyboard's LEDs) is opened read-write when its node is a
character device (the real ``/dev/hidgN``, or a pty standing in for one); the host's LED
report is read without blocking each time :attr:`HidGadgetWriter.leds` is asked for.

Which node belongs to which function is read from the gadget config (:func:`gadget_node`):
configfs creates ``hid.usb0``, ``hid.usb1``, ... in the order of ``[gadget] functions``, and
f_hid numbers their nodes ``/dev/hidg0``, ``/dev/hidg1``, ... in that order.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

from device.hid.descriptors import ABS_AXIS_MAX, ABS_MOUSE, HidFunction
from device.hid.reports import REPORT_TYPES, AbsMouseReport, KeyboardLeds, Report

log = logging.getLogger(__name__)

# ESHUTDOWN/ENODEV: f_hid with the gadget unbound; EPIPE/ENXIO: the emulated node's FIFO with
# no reader; EIO: the emulated keyboard node's pseudo-terminal (OUT reports) hung up.
UNPLUGGED_ERRNOS = frozenset({errno.ESHUTDOWN, errno.EPIPE, errno.ENODEV, errno.ENXIO,
                              errno.EIO})


class LinkState(Enum):
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"


class SendResult(Enum):
    SENT = "sent"
    DROPPED = "dropped"  # host not polling: retries used up
    DISCONNECTED = "disconnected"


@dataclass
class WriterStats:
    """Counters a run loop can export as metrics."""

    sent: int = 0
    dropped: int = 0
    retries: int = 0
    disconnects: int = 0
    reconnects: int = 0
    not_sent_disconnected: int = 0


def open_node(path: str | os.PathLike[str], read: bool = False) -> Callable[[], int]:
    """An opener for a hidg node (or any writable path), non-blocking. With ``read`` a
    character device is opened ``O_RDWR`` (to read OUT reports); anything else, such as the
    FIFO of an emulated node, ``O_WRONLY``."""

    def opener() -> int:
        mode = os.O_WRONLY
        if read and stat.S_ISCHR(os.stat(path).st_mode):
            mode = os.O_RDWR
        return os.open(path, mode | os.O_NONBLOCK | os.O_CLOEXEC)

    return opener


def gadget_node(gadget: Any, function: HidFunction, dev: str = "/dev") -> str:
    """The ``/dev/hidgN`` node of ``function`` in a :class:`~device.usb.identity.GadgetConfig`
    (N is its place among the config's HID functions); ValueError if the gadget lacks it."""
    for i, (_, f) in enumerate(gadget.hid_functions):
        if f == function:
            return f"{dev}/hidg{i}"
    listed = ", ".join(gadget.functions)
    raise ValueError(f"the {function.name} function is not in [gadget] functions ({listed})")


def released_report(function: HidFunction) -> Report:
    """The report that holds nothing down, for a function whose last report is unknown: the
    absolute pointer is parked at the centre of the screen."""
    if function == ABS_MOUSE:
        return AbsMouseReport(x=ABS_AXIS_MAX // 2, y=ABS_AXIS_MAX // 2)
    return REPORT_TYPES[function.name]()


class HidGadgetWriter:
    """Sends reports of one HID function through a non-blocking file descriptor.

    ``opener`` returns a fresh fd each time it is called (see :func:`open_node`); an
    ``OSError`` with an unplugged errno or ``ENOENT`` means "not connected yet".
    """

    def __init__(
        self,
        function: HidFunction,
        opener: Callable[[], int],
        *,
        retries: int = 3,
        backoff_s: float = 0.0005,
        reopen_interval_s: float = 0.5,
        on_state_change: Callable[[LinkState], None] | None = None,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if retries < 0 or backoff_s < 0 or reopen_interval_s < 0:
            raise ValueError("retries, backoff_s and reopen_interval_s must be >= 0")
        self.function = function
        self.stats = WriterStats()
        self._opener = opener
        self._retries = retries
        self._backoff_s = backoff_s
        self._reopen_interval_s = reopen_interval_s
        self._on_state_change = on_state_change
        self._sleep = sleep
        self._clock = clock
        self._fd: int | None = None
        self._last_open_try = -float("inf")
        self._last: Report | None = None
        self._ever_connected = False
        self._readable = False
        self._leds: KeyboardLeds | None = None

    @property
    def state(self) -> LinkState:
        return LinkState.CONNECTED if self._fd is not None else LinkState.DISCONNECTED

    def open(self) -> bool:
        """Try to open the node now; True if connected."""
        if self._fd is not None:
            return True
        self._last_open_try = self._clock()
        try:
            self._fd = self._opener()
        except OSError as e:
            if e.errno not in UNPLUGGED_ERRNOS | {errno.ENOENT}:
                raise
            log.debug("%s: not connected (%s)", self.function.name, e)
            return False
        if self._ever_connected:
            self.stats.reconnects += 1
        self._ever_connected = True
        self._readable = fcntl.fcntl(self._fd, fcntl.F_GETFL) & os.O_ACCMODE == os.O_RDWR
        self._last = None  # a re-enumerated host starts with nothing held
        self._notify(LinkState.CONNECTED)
        return True

    def send(self, report: Report) -> SendResult:
        """Write one report; never blocks longer than ``retries * backoff_s``."""
        if report.function != self.function:
            raise ValueError(
                f"report for {report.function.name!r} sent to the {self.function.name!r} writer"
            )
        if self._fd is None and not self._maybe_reopen():
            self.stats.not_sent_disconnected += 1
            return SendResult.DISCONNECTED
        result = self._write(report.to_bytes())
        if result is SendResult.SENT:
            self._last = report
        return result

    @property
    def leds(self) -> KeyboardLeds | None:
        """The host's last OUT report (keyboard LEDs), read now without blocking; None until
        the host has sent one, or when the node is not open read-write."""
        if self._fd is None or not self._readable or not self.function.output_report_length:
            return self._leds
        size = self.function.output_report_length
        while True:
            try:
                data = os.read(self._fd, size)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno not in UNPLUGGED_ERRNOS | {errno.EIO}:
                    raise
                break
            if len(data) != size:
                break
            self._leds = KeyboardLeds.from_bytes(data)
        return self._leds

    def release_all(self, force: bool = False) -> SendResult | None:
        """Send the report that holds nothing down if anything may be held; ``force`` sends
        it even when this writer has sent nothing (after a process that was killed). Returns
        the send's result, or None when there was nothing to release."""
        if force and self._last is None:
            if self._fd is None and not self.open():
                return SendResult.DISCONNECTED
            self._last = released_report(self.function)
            return self._write(self._last.to_bytes())
        if self._fd is None or self._last is None:
            return None
        released = self._last.released()
        if released == self._last:
            return None
        result = self._write(released.to_bytes())
        if result is SendResult.SENT:
            self._last = released
        return result

    def close(self) -> None:
        """Send release-all (best effort) and close the node."""
        self.release_all()
        self._last = None
        self._close_fd()

    def __enter__(self) -> HidGadgetWriter:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _maybe_reopen(self) -> bool:
        if self._clock() - self._last_open_try < self._reopen_interval_s:
            return False
        return self.open()

    def _write(self, data: bytes) -> SendResult:
        assert self._fd is not None
        for attempt in range(self._retries + 1):
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                if attempt < self._retries:
                    self.stats.retries += 1
                    self._sleep(self._backoff_s * (attempt + 1))
                continue
            except OSError as e:
                if e.errno not in UNPLUGGED_ERRNOS:
                    raise
                self._unplugged(e)
                return SendResult.DISCONNECTED
            if n != len(data):
                log.warning("%s: short write %d/%d", self.function.name, n, len(data))
                break
            self.stats.sent += 1
            return SendResult.SENT
        self.stats.dropped += 1
        return SendResult.DROPPED

    def _unplugged(self, e: OSError) -> None:
        log.info("%s: host gone (%s)", self.function.name, errno.errorcode.get(e.errno, e.errno))
        self.stats.disconnects += 1
        self._last = None
        self._close_fd()
        self._last_open_try = self._clock()

    def _close_fd(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        os.close(fd)
        self._notify(LinkState.DISCONNECTED)

    def _notify(self, state: LinkState) -> None:
        if self._on_state_change is not None:
            self._on_state_change(state)
