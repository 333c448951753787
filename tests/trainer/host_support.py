"""What the HOST tests share: `pinfactory host` as a user runs it, and a daemon started for a
test and always stopped (and killed, should `stop` fail) afterwards."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def host_cli(*argv: str, umask: int = -1) -> subprocess.CompletedProcess:
    """`pinfactory host ARGV...` in a process of its own (`umask` -1: this process's)."""
    return subprocess.run([sys.executable, "-m", "device.command_line", "host", *argv],
                          capture_output=True, text=True, timeout=60, umask=umask)


@contextmanager
def running_host(state: Path, *options: str) -> Iterator[dict]:
    """A daemon on `state` with its console on a free loopback port (`options` added to
    `host start`); yields its ready.json (console URL, token, pid)."""
    started = host_cli("start", "--state-dir", str(state), "--port", "0", *options)
    assert started.returncode == 0, started.stderr
    ready = json.loads((state / "ready.json").read_text())
    try:
        yield ready
    finally:
        host_cli("stop", "--state-dir", str(state))
        try:
            os.kill(ready["pid"], 9)
        except ProcessLookupError:
            pass
