"""An emulated ``/dev/hidgN``: a FIFO whose read end is the host's interrupt-IN poll.

The device side opens the FIFO path exactly as it opens a real node (``O_WRONLY |
O_NONBLOCK``). The host side reads whole reports in :meth:`EmulatedGadgetEndpoint.poll` and
feeds them to an :class:`~device.hid.host.EmulatedHost`. Not calling ``poll`` is a host that
stopped polling: the pipe (shrunk to one page) fills and the kernel returns real ``EAGAIN``.
:meth:`unplug` closes the read end, so the next write gets real ``EPIPE`` and opens get
``ENXIO`` until :meth:`plug`.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from device.hid.descriptors import HidFunction
from device.hid.host import EmulatedHost

PIPE_CAPACITY = 4096  # the smallest a Linux pipe can be: one page


class EmulatedGadgetEndpoint:
    """Host side of one emulated HID function, backed by a FIFO at ``path``."""

    def __init__(self, path: str | os.PathLike[str], function: HidFunction, host: EmulatedHost):
        self.path = Path(path)
        self.function = function
        self.host = host
        self.raw: list[bytes] = []
        self._fd: int | None = None
        self._pending = b""
        os.mkfifo(self.path, 0o600)
        self.plug()

    @property
    def plugged(self) -> bool:
        return self._fd is not None

    def plug(self) -> None:
        """Connect the host: open the read end (enumeration)."""
        if self._fd is None:
            self._fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_CAPACITY)

    def unplug(self) -> None:
        """Disconnect: reports still in the pipe are lost and the host releases everything."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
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
            self.host.receive(self.function, report)
            count += 1
        return count

    def close(self) -> None:
        """Close the read end and remove the FIFO."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self.path.unlink(missing_ok=True)
