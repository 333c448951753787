"""Xvfb, the host's screen: started at a chosen mode, watched, and stopped with nothing left.

:class:`XServer` starts ``Xvfb`` in a process group of its own. Without a display number it
lets Xvfb pick a free one (``-displayfd``), so several hosts run side by side; with one it
refuses a number already in use. Use it as a context manager: the server is stopped on exit,
also when the body raises.
"""

from __future__ import annotations

import os
import re
import select
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from trainer.library.procs import alive, kill_group

MODE_RE = re.compile(r"^(\d+)x(\d+)(?:x(\d+))?$")
DEPTHS = (16, 24)
MIN_SIZE, MAX_SIZE = 160, 8192
START_TIMEOUT_S = 15.0


@dataclass(frozen=True)
class ScreenMode:
    """Width, height and depth of an X screen."""

    width: int = 1280
    height: int = 720
    depth: int = 24

    @classmethod
    def parse(cls, text: str) -> ScreenMode:
        """``"1280x720"`` or ``"1280x720x24"``; ValueError naming the value and the limits."""
        m = MODE_RE.match(text.strip())
        if not m:
            raise ValueError(f"mode = {text!r}: expected WIDTHxHEIGHT or WIDTHxHEIGHTxDEPTH, "
                             "e.g. 1280x720x24")
        w, h = int(m[1]), int(m[2])
        depth = int(m[3]) if m[3] else 24
        for name, v in (("width", w), ("height", h)):
            if not MIN_SIZE <= v <= MAX_SIZE:
                raise ValueError(f"mode = {text!r}: {name} {v} out of range "
                                 f"{MIN_SIZE}..{MAX_SIZE}")
        if depth not in DEPTHS:
            raise ValueError(f"mode = {text!r}: depth {depth} must be one of "
                             f"{', '.join(map(str, DEPTHS))}")
        return cls(w, h, depth)

    def __str__(self) -> str:
        return f"{self.width}x{self.height}x{self.depth}"


def parse_display(display: str) -> int:
    """The number of an X display name ``":N"``; ValueError otherwise."""
    m = re.fullmatch(r":(\d+)(?:\.0)?", display.strip())
    if not m:
        raise ValueError(f"display = {display!r}: expected :N, e.g. :99")
    return int(m[1])


def display_in_use(number: int) -> bool:
    """True if display ``:number`` has a lock file of a live server or a socket."""
    lock = Path(f"/tmp/.X{number}-lock")
    if lock.exists():
        try:
            pid = int(lock.read_text().strip())
        except (OSError, ValueError):
            return True
        if alive(pid):
            return True
    return Path(f"/tmp/.X11-unix/X{number}").exists() and lock.exists()


def check_display(display: str, timeout_s: float = 2.0) -> None:
    """Raise RuntimeError, one line, when no X server answers on ``display``."""
    from Xlib import display as xdisplay
    from Xlib.error import DisplayError

    parse_display(display)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            xdisplay.Display(display).close()
            return
        except DisplayError as exc:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no X server on display {display} ({exc}); start one "
                                   "with `pinfactory webhost run` or Xvfb") from None
            time.sleep(0.05)


class XServer:
    """An Xvfb server at ``mode`` on ``display`` (":N"; None picks a free number)."""

    def __init__(self, mode: ScreenMode | str = ScreenMode(), display: str | None = None,
                 binary: str = "Xvfb") -> None:
        self.mode = ScreenMode.parse(mode) if isinstance(mode, str) else mode
        self._number = None if display is None else parse_display(display)
        self.binary = binary
        self.proc: subprocess.Popen | None = None
        self.display: str | None = None
        self._log = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self) -> XServer:
        """Start Xvfb and wait until it accepts connections; RuntimeError if it cannot."""
        exe = shutil.which(self.binary)
        if exe is None:
            raise RuntimeError(f"{self.binary} not found on PATH: install the xvfb package "
                               "(apt-get install xvfb, or scripts/setup.sh)")
        if self._number is not None and display_in_use(self._number):
            raise RuntimeError(f"display :{self._number} is already in use (/tmp/.X"
                               f"{self._number}-lock); pick another or leave --display out")
        args = [exe, "-screen", "0", str(self.mode), "-nolisten", "tcp", "-noreset",
                "+extension", "XTEST", "+extension", "MIT-SHM"]
        self._log = tempfile.TemporaryFile()
        read_fd, write_fd = os.pipe()
        try:
            if self._number is not None:
                args.insert(1, f":{self._number}")
            args += ["-displayfd", str(write_fd)]
            self.proc = subprocess.Popen(args, pass_fds=(write_fd,), start_new_session=True,
                                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=self._log)
            os.close(write_fd)
            write_fd = -1
            number = self._read_number(read_fd)
        except BaseException:
            self.stop()
            raise
        finally:
            os.close(read_fd)
            if write_fd >= 0:
                os.close(write_fd)
        self.display = f":{number}"
        try:
            check_display(self.display, timeout_s=5.0)
        except BaseException:
            self.stop()
            raise
        return self

    def _read_number(self, fd: int) -> int:
        assert self.proc is not None
        buf = b""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not buf.endswith(b"\n"):
            left = deadline - time.monotonic()
            ready = select.select([fd], [], [], max(left, 0))[0] if left > 0 else []
            chunk = os.read(fd, 32) if ready else b""
            if not chunk:
                err = self._stderr_tail()
                what = "exited" if self.proc.poll() is not None else "did not start"
                raise RuntimeError(f"Xvfb {what} within {START_TIMEOUT_S:.0f} s"
                                   + (f": {err}" if err else ""))
            buf += chunk
        return int(buf.strip())

    def _stderr_tail(self) -> str:
        assert self.proc is not None and self._log is not None
        if self.proc.poll() is None:
            return ""
        self._log.seek(0)
        lines = [ln for ln in self._log.read().decode(errors="replace").splitlines()
                 if ln.strip()]
        return lines[-1].strip() if lines else ""

    @property
    def running(self) -> bool:
        """True while the server process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """Stop the server's whole process group (idempotent)."""
        proc, self.proc = self.proc, None
        kill_group(proc)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> XServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
