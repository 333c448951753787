"""Writing reports to a ``/dev/hidgN`` node without ever blocking the control loop.

The node is opened non-blocking. ``EAGAIN`` means the host has not polled the interrupt
endpoint since the last report (f_hid keeps one IN request: ``f_hidg_write`` returns
``-EAGAIN`` while ``write_pending`` is set); the writer retries within a bounded budget and
then counts the report as dropped. The budget is ``retries`` backoffs, or, given the host's
polling period (``poll_interval_s``, see :mod:`device.hid.timing`: bInterval and the USB
speed), :data:`RETRY_POLLS` periods: at full speed f_hid's IN endpoint is polled every 10 ms,
so a fixed 3 ms budget dropped a release that followed its press. A dropped report that lets
go of something held (a release) is not forgotten: it is kept (:attr:`pending_release`,
counted in ``releases_dropped``) and sent before the next report, or by
:meth:`HidGadgetWriter.retry_pending` (the HID sink calls it from a timer), until it is through
or the host is gone (which releases everything itself).

``ESHUTDOWN`` (what f_hid returns once the host has gone), ``EPIPE``, ``ENODEV`` and ``ENXIO``
mean unplugged: the writer closes the node, moves to :attr:`LinkState.DISCONNECTED` and tells
the listener; later sends try to reopen at most once per ``reopen_interval_s``.
:meth:`HidGadgetWriter.release_all` (and close) sends the release report of whatever is held.

A function with an OUT report (the keyboard's LEDs) is opened read-write when its node is a
character device (the real ``/dev/hidgN``, or a pty standing in for one). f_hid queues only
``qlen`` (4, ``hidg_alloc``) OUT requests (``hidg_set_alt``); each completed one waits on
``completed_out_req`` (``hidg_intout_complete``) and is queued again only once it is read
(``f_hidg_intout_read``). A device that never reads leaves the OUT endpoint with no request
after four LED reports, and the host's next LED write hangs. So every send and release drains
the OUT reports (non-blocking reads until ``EAGAIN``) and keeps the latest LED state
(:attr:`HidGadgetWriter.leds`), and :meth:`HidGadgetWriter.watch` drains them from an event
loop whenever the node is readable (``f_hidg_poll``: ``EPOLLIN`` while a completed request
waits), so a long run without sends (no signal, a held action) never starves the endpoint.

Which node belongs to which function is read from the gadget config (:func:`gadget_node`):
configfs creates ``hid.usb0``, ``hid.usb1``, ... in the order of ``[gadget] functions``, and
f_hid numbers their nodes ``/dev/hidg0``, ``/dev/hidg1``, ... in that order.
"""

from __future__ import annotations

import asyncio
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
from device.hid.reports import REPORT_TYPES, AbsMouseReport, KeyboardLeds, Report, releases

log = logging.getLogger(__name__)

# ESHUTDOWN/ENODEV: f_hid with the gadget unbound; EPIPE/ENXIO: the emulated node's FIFO with
# no reader; EIO: the emulated keyboard node's pseudo-terminal (OUT reports) hung up.
UNPLUGGED_ERRNOS = frozenset({errno.ESHUTDOWN, errno.EPIPE, errno.ENODEV, errno.ENXIO,
                              errno.EIO})
#: With a known polling period, a report may wait this many periods for the host to take the
#: one before it: from any phase, the next poll comes within one period; the second covers a
#: poll the host skipped (a busy host controller).
RETRY_POLLS = 2
#: ... retried this many times per period.
RETRIES_PER_POLL = 4
#: While watched, a closed node is tried again every ``reopen_interval_s``, at least this.
MIN_REWATCH_S = 0.01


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
    out_reports: int = 0  # OUT (LED) reports read from the node
    releases_dropped: int = 0  # releases that missed their budget and were kept to resend
    releases_resent: int = 0  # kept releases that went through later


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
        poll_interval_s: float | Callable[[], float | None] | None = None,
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
        self._poll_interval = poll_interval_s
        self._interval_s: float | None = None
        self._on_state_change = on_state_change
        self._sleep = sleep
        self._clock = clock
        self._fd: int | None = None
        self._last_open_try = -float("inf")
        self._last: Report | None = None
        self._pending: Report | None = None
        self._ever_connected = False
        self._readable = False
        self._leds: KeyboardLeds | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._watched: int | None = None
        self._rewatch: asyncio.TimerHandle | None = None
        self._refresh_interval()

    @property
    def state(self) -> LinkState:
        """Whether the node is open (the host is there, as far as the writer knows)."""
        return LinkState.CONNECTED if self._fd is not None else LinkState.DISCONNECTED

    @property
    def poll_interval_s(self) -> float | None:
        """The host's polling period of the IN endpoint as of the last open (None: unknown,
        the ``retries`` budget applies)."""
        return self._interval_s

    @property
    def pending_release(self) -> Report | None:
        """A release that missed its budget and is still to be sent, or None."""
        return self._pending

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
        self._pending = None
        self._refresh_interval()  # a re-plug may have negotiated another speed
        self._watch_fd()
        self._notify(LinkState.CONNECTED)
        return True

    def send(self, report: Report) -> SendResult:
        """Write one report (after a kept release, if any); never blocks longer than its
        retry budget (see the module's docstring)."""
        if report.function != self.function:
            raise ValueError(
                f"report for {report.function.name!r} sent to the {self.function.name!r} writer"
            )
        if self._fd is None and not self._maybe_reopen():
            self.stats.not_sent_disconnected += 1
            return SendResult.DISCONNECTED
        self.drain_out()
        if self._pending is not None:
            self.retry_pending(wait=True)
        if self._fd is None:  # the drain or the kept release found the host gone
            self.stats.not_sent_disconnected += 1
            return SendResult.DISCONNECTED
        return self._send_state(report)

    def retry_pending(self, wait: bool = False) -> SendResult | None:
        """Send the kept release, if there is one: once, or with ``wait`` within the retry
        budget. Returns the write's result, or None when there was nothing to send. A retry
        that fails again is not counted as another drop."""
        if self._pending is None:
            return None
        if self._fd is None:  # the host has gone, and with it everything it held
            self._pending = None
            return None
        result = self._write(self._pending.to_bytes(), wait=wait, count_drop=False)
        if result is SendResult.SENT:
            self._last, self._pending = self._pending, None
            self.stats.releases_resent += 1
        return result

    def drain_out(self) -> KeyboardLeds | None:
        """Read every OUT report the host has sent, without blocking, and return the latest
        LED state (None until the host has sent one, or when the node is not open
        read-write). Each read hands one of f_hid's OUT requests back to the endpoint."""
        if self._fd is None or not self._readable or not self.function.output_report_length:
            return self._leds
        size = self.function.output_report_length
        while self._fd is not None:
            try:
                data = os.read(self._fd, size)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno not in UNPLUGGED_ERRNOS:
                    raise
                self._unplugged(e)  # f_hidg_intout_read: -ESHUTDOWN once disabled
                break
            if not data:  # end of file: the other side has gone
                self._unplugged(OSError(errno.EIO, "end of file on the node"))
                break
            if len(data) != size:
                log.warning("%s: OUT report of %d bytes, expected %d", self.function.name,
                            len(data), size)
                continue
            self._leds = KeyboardLeds.from_bytes(data)
            self.stats.out_reports += 1
        return self._leds

    @property
    def leds(self) -> KeyboardLeds | None:
        """The host's last OUT report (keyboard LEDs), read now without blocking; None until
        the host has sent one, or when the node is not open read-write."""
        return self.drain_out()

    def watch(self, loop: asyncio.AbstractEventLoop | None) -> None:
        """Drain the OUT reports from ``loop`` whenever the node has one; None stops. A
        closed node is opened now (at most once per ``reopen_interval_s``): f_hid completes
        OUT requests whether or not the node is open, so it must be open and read from the
        start. Every reopen watches again. Call from the loop's thread."""
        if loop is not self._loop:
            self._unwatch_fd()
            self._cancel_rewatch()
            self._loop = loop
        if loop is None:
            return
        if self._fd is None:
            self._rewatch_now()  # open() watches the new descriptor
        elif self._watched is None:
            self._watch_fd()

    def release_all(self, force: bool = False) -> SendResult | None:
        """Send the report that holds nothing down if anything may be held; ``force`` sends
        it even when this writer has sent nothing (after a process that was killed). Returns
        the send's result, or None when there was nothing to release. A release that misses
        its budget is kept and resent (see :meth:`retry_pending`)."""
        if force and self._last is None:
            if self._fd is None and not self.open():
                return SendResult.DISCONNECTED
            self._last = released_report(self.function)
            return self._write(self._last.to_bytes())
        if self._fd is not None:
            self.drain_out()
        if self._fd is None or self._last is None:
            self._pending = None
            return None
        released = self._last.released()
        if released == self._last:
            self._pending = None
            return None
        self._pending = None  # superseded: this release lets go of everything
        return self._send_state(released)

    def close(self) -> None:
        """Send release-all (best effort), stop watching and close the node."""
        self.release_all()
        self._last = self._pending = None
        self.watch(None)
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

    def _refresh_interval(self) -> None:
        p = self._poll_interval
        self._interval_s = p() if callable(p) else p

    def _delays(self) -> list[float]:
        """The sleeps between a report's attempts: ``RETRY_POLLS`` polling periods in
        ``RETRIES_PER_POLL`` steps each, or the ``retries`` growing backoffs."""
        if self._interval_s is not None:
            step = self._interval_s / RETRIES_PER_POLL
            return [step] * (RETRY_POLLS * RETRIES_PER_POLL)
        return [self._backoff_s * (i + 1) for i in range(self._retries)]

    def _send_state(self, report: Report) -> SendResult:
        """Write a report that replaces the host's state; a dropped release is kept."""
        release = self._last is not None and releases(self._last, report)
        result = self._write(report.to_bytes())
        if result is SendResult.SENT:
            self._last, self._pending = report, None
        elif result is SendResult.DROPPED and release:
            self._pending = report
            self.stats.releases_dropped += 1
            log.warning("%s: release not taken by the host within %.1f ms; kept to resend",
                        self.function.name, sum(self._delays()) * 1e3)
        return result

    def _write(self, data: bytes, wait: bool = True, count_drop: bool = True) -> SendResult:
        assert self._fd is not None
        delays = self._delays() if wait else []
        for attempt in range(len(delays) + 1):
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                if attempt < len(delays):
                    self.stats.retries += 1
                    self._sleep(delays[attempt])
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
        if count_drop:
            self.stats.dropped += 1
        return SendResult.DROPPED

    def _unplugged(self, e: OSError) -> None:
        log.info("%s: host gone (%s)", self.function.name, errno.errorcode.get(e.errno, e.errno))
        self.stats.disconnects += 1
        self._last = self._pending = None
        self._close_fd()
        self._last_open_try = self._clock()
        self._schedule_rewatch()  # watched: the node is reopened when the host is back

    def _close_fd(self) -> None:
        if self._fd is None:
            return
        self._unwatch_fd()
        fd, self._fd = self._fd, None
        os.close(fd)
        self._notify(LinkState.DISCONNECTED)

    def _watch_fd(self) -> None:
        loop = self._loop
        if (loop is None or loop.is_closed() or self._fd is None or not self._readable
                or not self.function.output_report_length):
            return
        loop.add_reader(self._fd, self.drain_out)
        self._watched = self._fd

    def _rewatch_now(self) -> None:
        self._rewatch = None
        if self._loop is None or self._fd is not None:
            return
        if not self._maybe_reopen():
            self._schedule_rewatch()

    def _schedule_rewatch(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed() or self._rewatch is not None:
            return
        delay = max(self._reopen_interval_s, MIN_REWATCH_S)
        self._rewatch = loop.call_later(delay, self._rewatch_now)

    def _cancel_rewatch(self) -> None:
        if self._rewatch is not None:
            self._rewatch.cancel()
            self._rewatch = None

    def _unwatch_fd(self) -> None:
        if self._watched is not None and self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self._watched)
        self._watched = None

    def _notify(self, state: LinkState) -> None:
        if self._on_state_change is not None:
            self._on_state_change(state)
