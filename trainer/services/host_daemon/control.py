"""The client side of the host daemon: start it detached, ask its control socket, stop it."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bridge.secure_files import ensure_private_dir, open_private_log

DEFAULT_STATE = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local/state")) \
    / "pinfactory" / "host"


def request(state_dir: str | Path, op: str, timeout_s: float = 30.0, **fields: Any) -> dict:
    """One control request; RuntimeError with the daemon's one-line error when it refuses,
    OSError naming the socket when no daemon listens there."""
    path = Path(state_dir) / "control.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise OSError(f"no host daemon at {path} (start one with `pinfactory host start "
                          f"--state-dir {state_dir}`)") from None
        sock.sendall(json.dumps({"op": op, **fields}).encode() + b"\n")
        reply = json.loads(sock.makefile("rb").readline() or b"{}")
    finally:
        sock.close()
    if not reply.get("ok"):
        raise RuntimeError(reply.get("error", "the daemon gave no answer"))
    return reply


def start_daemon(state_dir: str | Path, daemon_args: list[str], timeout_s: float = 60.0) -> dict:
    """Start the daemon in a session of its own; its ready record once it listens.

    The state directory is created 0700 (an existing one owned or writable by another user
    is refused in one line); ``host.log`` is 0600 and never holds the console token."""
    state = ensure_private_dir(state_dir)
    ready = state / "ready.json"
    if ready.exists():
        pid = json.loads(ready.read_text()).get("pid")
        if pid and _alive(pid):
            raise RuntimeError(f"a host daemon already runs for {state} (pid {pid}); "
                               "`pinfactory host stop` it first")
        ready.unlink()
    log = open_private_log(state / "host.log")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "trainer.services.host_daemon.daemon",
                                 str(state), *daemon_args], stdin=subprocess.DEVNULL, stdout=log,
                                stderr=log, start_new_session=True)
    finally:
        os.close(log)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if ready.exists():
            return json.loads(ready.read_text())
        if proc.poll() is not None:
            line = _last_line(state / "host.log").removeprefix("host daemon: error: ")
            raise RuntimeError(f"the host daemon exited (status {proc.returncode}): {line}")
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"the host daemon did not report ready within {timeout_s:g} s "
                       f"(log: {state / 'host.log'})")


def stop_daemon(state_dir: str | Path, timeout_s: float = 30.0) -> int:
    """Ask the daemon to stop its services and exit; waits for it. Returns its pid."""
    ready = Path(state_dir) / "ready.json"
    pid = json.loads(ready.read_text())["pid"] if ready.exists() else None
    request(state_dir, "stop")
    end = time.monotonic() + timeout_s
    while pid and _alive(pid):
        if time.monotonic() > end:
            raise RuntimeError(f"the host daemon (pid {pid}) did not stop within {timeout_s:g} s")
        time.sleep(0.05)
    return pid or 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child of ours has exited
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (OSError, IndexError):
        return True


def _last_line(path: Path) -> str:
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"
