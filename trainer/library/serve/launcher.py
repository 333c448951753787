"""Start a policy server process and wait for its one ready signal.

Every server process (``pinfactory serve``, whatever its handler) announces that it listens
by printing one JSON line on standard output::

    {"event": "ready", "transport": "tcp", "host": "127.0.0.1", "port": 40123, ...}

(``announce_ready``; a Unix socket gives ``"path"`` instead of host and port). ``ServerProcess``
starts such a process, waits for that line at most ``timeout_s``, and stops the process on
exit: SIGTERM, then it closes its standard input (a server started with ``--until-eof`` stops
there too, which covers a parent that dies without stopping it) and, after ``grace_s``,
SIGKILL. A process that exits or stays silent before it is
ready raises ``ServerStartError`` with the end of its standard error.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from typing import Any

READY_EVENT = "ready"
STDERR_TAIL_LINES = 15


class ServerStartError(RuntimeError):
    """A server process exited, or said nothing, before it was ready."""


def announce_ready(transport: str, address: Any, **extra: Any) -> dict[str, Any]:
    """Print the ready line for a server bound to ``address`` (``(host, port)`` or a path)."""
    record: dict[str, Any] = {"event": READY_EVENT, "transport": transport}
    if isinstance(address, tuple):
        record |= {"host": address[0], "port": int(address[1])}
    elif transport == "nexus":  # hub URLs; ``extra`` names the subject and queue group
        record["url"] = str(address)
    else:
        record["path"] = str(address)
    record |= extra
    print(json.dumps(record), flush=True)
    return record


def serve_command(handler: str, target: str | os.PathLike[str], *args: str) -> list[str]:
    """The command line of ``pinfactory serve`` with ``handler`` for a parent process."""
    return [sys.executable, "-m", "device.command_line", "serve", os.fspath(target),
            "--handler", handler, "--until-eof", *args]


class ServerProcess:
    """A server subprocess, ready once entered as a context manager (or after ``start``)."""

    def __init__(self, argv: Sequence[str], *, timeout_s: float = 120.0, grace_s: float = 5.0,
                 env: dict[str, str] | None = None, name: str = "policy server") -> None:
        self.argv = list(argv)
        self.timeout_s = timeout_s
        self.grace_s = grace_s
        self.env = env
        self.name = name
        self.ready: dict[str, Any] = {}
        self._proc: subprocess.Popen | None = None
        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8", errors="replace")
        self._lines: queue.Queue[str | None] = queue.Queue()

    @property
    def pid(self) -> int:
        """The server process's id."""
        assert self._proc is not None, "not started"
        return self._proc.pid

    @property
    def host(self) -> str:
        return self.ready["host"]

    @property
    def port(self) -> int:
        return self.ready["port"]

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` from the ready line."""
        return self.host, self.port

    def start(self) -> ServerProcess:
        """Start the process and wait for its ready line; ServerStartError otherwise."""
        self._proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=self._stderr, text=True, env=self.env)
        threading.Thread(target=self._read_stdout, daemon=True,
                         name=f"{self.name}-stdout").start()
        try:
            self.ready = self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _read_stdout(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        waiting = True
        try:
            for line in self._proc.stdout:  # after the ready line, keep the pipe drained
                if waiting:
                    self._lines.put(line)
                    waiting = _ready_record(line) is None
        except (OSError, ValueError):  # closed by stop()
            pass
        self._lines.put(None)

    def _wait_ready(self) -> dict[str, Any]:
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServerStartError(f"{self.name} did not report ready within "
                                       f"{self.timeout_s:g} s{self._stderr_tail()}")
            try:
                line = self._lines.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            if line is None:  # stdout closed: the process is exiting
                assert self._proc is not None
                try:
                    code = self._proc.wait(5)
                except subprocess.TimeoutExpired:
                    code = None
                raise ServerStartError(f"{self.name} exited (status {code}) before it was "
                                       f"ready{self._stderr_tail()}")
            record = _ready_record(line)
            if record is not None:
                return record

    def stderr_text(self) -> str:
        """Everything the process has written to standard error so far."""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()

    def _stderr_tail(self) -> str:
        lines = self.stderr_text().strip().splitlines()[-STDERR_TAIL_LINES:]
        return (": " + "\n".join(lines)) if lines else " (no output on stderr)"

    def stop(self) -> int | None:
        """SIGTERM, close stdin, then SIGKILL after ``grace_s``; returns the exit status."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            # SIGTERM first: once the server has begun stopping (on stdin's end) it no longer
            # handles the signal, and a late one would kill it mid-shutdown.
            proc.terminate()
        if proc.stdin is not None and not proc.stdin.closed:
            try:
                proc.stdin.close()
            except OSError:
                pass
        try:
            code = proc.wait(self.grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        return code

    def close(self) -> None:
        """Stop the process and discard its captured standard error."""
        self.stop()
        self._stderr.close()

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ready_record(line: str) -> dict[str, Any] | None:
    line = line.strip()
    if not line.startswith("{"):
        return None
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    return record if isinstance(record, dict) and record.get("event") == READY_EVENT else None
