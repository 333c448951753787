"""The file manager's window as AT-SPI describes it, read through Debian's Python.

:class:`LayoutReader` keeps one child process, ``/usr/bin/python3 atspi_probe.py``, on the
host's private session bus (``python3-pyatspi`` is built for the system interpreter, which
the project's virtual environment is not), and asks it for the layout of a process's window:
the open folder (location bar), the list view's rows with their screen boxes and selection,
the menu bar, the items of an open menu, and an open dialog. See ``atspi_probe.py``.
"""

from __future__ import annotations

import json
import select
import subprocess
import time
from pathlib import Path
from typing import Any

from trainer.hosts.fileshost.file_manager import SYSTEM_PYTHON, private_env
from trainer.library.procs import kill_group

PROBE = Path(__file__).with_name("atspi_probe.py")
ANSWER_TIMEOUT_S = 10.0


class LayoutReader:
    """Reads window layouts over the session bus ``bus`` (one probe process)."""

    def __init__(self, bus: str, display: str, home: Path, runtime: Path) -> None:
        self.proc: subprocess.Popen | None = subprocess.Popen(
            [SYSTEM_PYTHON, str(PROBE)], env=private_env(home, runtime, display, bus),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, bufsize=1, start_new_session=True)

    def read(self, pid: int) -> dict[str, Any]:
        """The layout of process ``pid``'s window (``{"error": ...}`` while it has none)."""
        proc = self.proc
        if proc is None or proc.poll() is not None:
            raise RuntimeError("the AT-SPI probe is not running")
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps({"pid": int(pid)}) + "\n")
        proc.stdin.flush()
        ready = select.select([proc.stdout], [], [], ANSWER_TIMEOUT_S)[0]
        if not ready:
            self.close()
            raise RuntimeError(f"the AT-SPI probe did not answer within {ANSWER_TIMEOUT_S:g} s")
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError("the AT-SPI probe exited")
        return json.loads(line)

    def wait(self, pid: int, ready: Any, timeout_s: float = 10.0) -> dict[str, Any]:
        """Read until ``ready(layout)`` holds; RuntimeError with the last layout on timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            lay = self.read(pid)
            if not lay.get("error") and ready(lay):
                return lay
            if time.monotonic() > deadline:
                raise RuntimeError(f"the file manager's window did not get ready within "
                                   f"{timeout_s:g} s (last layout: {json.dumps(lay)[:300]})")
            time.sleep(0.05)

    def close(self) -> None:
        """Stop the probe (idempotent)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            for stream in (proc.stdin, proc.stdout):
                try:
                    stream.close()
                except OSError:
                    pass
            kill_group(proc)
