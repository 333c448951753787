"""Child processes that are never left behind: process groups, markers, death with the parent.

Each process is started in a session (and so a process group) of its own; stopping sends
SIGTERM to the whole group, waits, then SIGKILL. Processes that left the group (Chromium's
zygote and renderers can) are found by a marker string in their command line, such as a
throwaway profile directory only they were given. A child that must not outlive the process
that started it calls `die_with_parent` (for example as ``preexec_fn``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def alive(pid: int) -> bool:
    """True if process ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"


def pids_with(marker: str) -> list[int]:
    """Process ids whose command line contains ``marker`` (never this process)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmdline and alive(int(entry.name)):
            found.append(int(entry.name))
    return found


def descendants(pid: int) -> list[int]:
    """The live processes below ``pid`` (children, their children, ...), from /proc; for
    helpers a daemon spawned that may leave its process group (D-Bus activated services)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, stack = [], list(children.get(pid, []))
    while stack:
        child = stack.pop()
        if alive(child):
            out.append(child)
        stack.extend(children.get(child, []))
    return out


def group_members(pgid: int) -> list[int]:
    """The live processes of process group ``pgid`` (also those that double-forked away from
    their parent but kept the group, as D-Bus activated daemons do)."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if len(fields) > 2 and fields[2] == str(pgid) and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def kill_group(proc: subprocess.Popen | None, timeout_s: float = 3.0) -> None:
    """SIGTERM the process group of ``proc`` (a session leader), then SIGKILL; reap it."""
    if proc is None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=timeout_s)
            # the leader is gone; give the rest of the group the same signal once more
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            break
        except subprocess.TimeoutExpired:
            continue
    if proc.poll() is None:
        proc.wait(timeout=timeout_s)


def kill_pids(pids: list[int], timeout_s: float = 3.0) -> None:
    """SIGTERM each of ``pids`` (processes this host started), then SIGKILL what remains."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and any(alive(p) for p in pids):
            time.sleep(0.02)
        pids = [p for p in pids if alive(p)]
        if not pids:
            return


def die_with_parent() -> None:
    """Ask Linux for SIGTERM when this process's parent dies, however it dies (best effort:
    a no-op elsewhere); a parent already gone ends this process at once."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:  # the parent died before we asked
        os.kill(os.getpid(), signal.SIGTERM)
