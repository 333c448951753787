"""An emulated ``/dev/hidgN``: a FIFO whose read end is the host's interrupt-IN poll.

The device side opens the FIFO path exactly as it opens a real node (``O_WRONLY |
O_NONBLOCK``). The host side reads whole reports in :meth:`EmulatedGadgetEndpoint.poll` and
feeds them to an :class:`~device.hid.host.EmulatedHost`. Not calling ``poll`` is a host that
stopped polling: the pipe (shrunk to one page) fills and the kernel returns real ``EAGAIN``.
:meth:`unplug` closes the read end, so the next write gets real ``EPIPE`` and opens get
``ENXIO`` until :meth:`plug`.

With ``out_reports`` a function that has an OUT report (the keyboard's LEDs) is backed by a
pseudo-terminal in raw mode instead, with ``path`` a link to its slave: a character device,
so the device's writer opens it read-write as it opens the real node, and the host's
:meth:`send_output` reaches the writer's LED read. With ``qlen`` the OUT endpoint keeps
f_hid's rule: it has ``qlen`` requests (``hidg_set_alt`` queues ``hidg->qlen``, 4 in
``hidg_alloc``), a completed one waits on ``completed_out_req`` (``hidg_intout_complete``) and
goes back to the endpoint only once the device has read it (``f_hidg_intout_read``). So while
``qlen`` reports lie unread on the pseudo-terminal the endpoint has no request and NAKs the
host: :meth:`send_output` returns False and delivers nothing, as a host's LED write then
hangs.
"""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import termios
import time
import tty
from pathlib import Path

from device.hid.descriptors import HidFunction
from device.hid.host import EmulatedHost

PIPE_CAPACITY = 4096  # the smallest a Linux pipe can be: one page
F_HID_QLEN = 4  # OUT requests f_hid queues (hidg_alloc: hidg->qlen = 4)
FLUSH_WAIT_S = 0.05
RAW_KEPT = 1024
"""The latest raw reports an endpoint keeps in ``raw`` (for inspection): once it holds twice
this many the older ones are dropped, so a host that runs for months holds at most 2 x 1024."""


class EmulatedGadgetEndpoint:
    """Host side of one emulated HID function, backed by a FIFO at ``path``."""

    def __init__(self, path: str | os.PathLike[str], function: HidFunction, host: EmulatedHost,
                 *, out_reports: bool = False, qlen: int | None = None):
        if qlen is not None and qlen < 1:
            raise ValueError(f"qlen = {qlen}: must be at least 1 (or None: unlimited)")
        self.path = Path(path)
        self.qlen = qlen
        self.out_naks = 0
        self.function = function
        self.host = host
        self.raw: list[bytes] = []
        self._fd: int | None = None
        self._slave: int | None = None
        self._pending = b""
        self.out_reports = out_reports and function.output_report_length > 0
        if not self.out_reports:
            os.mkfifo(self.path, 0o600)
        self.plug()

    @property
    def plugged(self) -> bool:
        return self._fd is not None

    def plug(self) -> None:
        """Connect the host: open the read end (enumeration)."""
        if self._fd is None and self.out_reports:
            self._fd, self._slave = pty.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._fd, False)
            os.set_inheritable(self._fd, False)
            self.path.unlink(missing_ok=True)
            self.path.symlink_to(os.ttyname(self._slave))
        elif self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_CAPACITY)

    def fileno(self) -> int:
        """The host side's descriptor, to wait on with select (OSError when unplugged)."""
        if self._fd is None:
            raise OSError(f"{self.path}: unplugged")
        return self._fd

    def send_output(self, data: bytes) -> bool:
        """Send an OUT report (host to device), e.g. the keyboard's LED byte. False (and
        nothing delivered, counted in ``out_naks``) while ``qlen`` reports are unread."""
        if not self.out_reports or self._fd is None:
            raise OSError(f"{self.path}: no OUT report path (out_reports=False or unplugged)")
        if len(data) != self.function.output_report_length:
            raise ValueError(f"{self.function.name} OUT report is {len(data)} bytes, expected "
                             f"{self.function.output_report_length}")
        unread = self.unread_out_reports()
        if self.qlen is not None and unread >= self.qlen:
            self.out_naks += 1
            return False
        os.write(self._fd, data)
        # The pty hands the bytes to the reading side from a kernel worker (flush_to_ldisc);
        # wait until they are readable there, so the next count sees them (or the device
        # has read them meanwhile: then the count stops growing and the wait ends).
        deadline = time.monotonic() + FLUSH_WAIT_S
        while self.unread_out_reports() <= unread and time.monotonic() < deadline:
            time.sleep(0.0002)
        return True

    def unread_out_reports(self) -> int:
        """OUT reports sent and not yet read by the device (f_hid's completed requests)."""
        if self._slave is None:
            return 0
        raw = fcntl.ioctl(self._slave, termios.FIONREAD, b"\0" * 4)
        return struct.unpack("i", raw)[0] // self.function.output_report_length

    def unplug(self) -> None:
        """Disconnect: reports still in the pipe are lost and the host releases everything."""
        if self._fd is not None:
            self._close_fds()
            self._pending = b""
            self.host.release_all()

    def poll(self, max_reports: int | None = None) -> int:
        """Read and apply up to ``max_reports`` whole reports; returns how many."""
        if self._fd is None:
            return 0
        size = self.function.report_length
        count = 0
        while max_reports is None or count < max_reports:
            if len(self._pending) < size:
                try:
                    chunk = os.read(self._fd, size - len(self._pending))
                except BlockingIOError:
                    break
                if not chunk:
                    break  # no writer right now
                self._pending += chunk
                continue
            report, self._pending = self._pending[:size], self._pending[size:]
            self.raw.append(report)
            if len(self.raw) >= 2 * RAW_KEPT:
                del self.raw[:-RAW_KEPT]  # bounded: only the latest reports are kept
            self.host.receive(self.function, report)
            count += 1
        return count

    def close(self) -> None:
        """Close the read end and remove the FIFO (or the pseudo-terminal's link)."""
        self._close_fds()
        self.path.unlink(missing_ok=True)

    def _close_fds(self) -> None:
        for fd in (self._fd, self._slave):
            if fd is not None:
                os.close(fd)
        self._fd = self._slave = None
