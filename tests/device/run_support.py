"""What the `device run` tests share: a policy server on loopback (in a thread, or as its own
process that can be killed and started again on the same port), a `device run` process holding
keys on an emulated /dev/hidg0, the device unit's ExecStopPost command, and a capture plug-in
whose emulated display a test can unplug or switch while the run loop reads it."""

from __future__ import annotations

import asyncio
import os
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bridge import serve_tcp

UNIT = Path(__file__).parents[2] / "firmware/systemd/pinfactory-device.service"


class ServerThread:
    """A bridge server on its own event loop thread, answering every DATA with
    ``answer(seq)`` (default: action 1) and recording each body's shape (``shapes``) and the
    monotonic time it came (``times``). ``port`` 0 picks a free port."""

    def __init__(self, answer=lambda seq: 1, port: int = 0) -> None:
        self.loop = asyncio.new_event_loop()
        self.shapes: list[tuple] = []
        self.times: list[float] = []
        started = threading.Event()

        def handler(session, data):
            self.shapes.append(tuple(data.body.data.shape))
            self.times.append(time.monotonic())
            return answer(data.seq)

        async def start():
            self.server = await serve_tcp("127.0.0.1", port, handler, keys=None)
            started.set()

        self.thread = threading.Thread(target=lambda: (self.loop.run_until_complete(start()),
                                                       self.loop.run_forever()), daemon=True)
        self.thread.start()
        started.wait(10)
        self.port = self.server.port

    @property
    def received(self) -> int:
        """DATA packets answered so far."""
        return len(self.times)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


SERVER_SCRIPT = """
import asyncio, sys
import numpy as np
from bridge import serve_tcp

async def main(port):
    def handler(session, data):
        print(data.seq, flush=True)
        return np.array([1, 1, 1])
    server = await serve_tcp("127.0.0.1", port, handler, keys=None)
    print("port", server.port, flush=True)
    await asyncio.Event().wait()

asyncio.run(main(int(sys.argv[1])))
"""


class ServerProcess:
    """A policy server in a process of its own, answering every DATA with the chord
    (1, 1, 1): `kill` is a server that dies (the kernel closes its sockets), and a new one
    on the same ``port`` is that server restarted."""

    def __init__(self, port: int = 0, timeout: float = 20.0) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", SERVER_SCRIPT, str(port)],
                                     stdout=subprocess.PIPE, text=True,
                                     cwd=Path(__file__).parents[2])
        first = self.proc.stdout.readline().split()
        if first[:1] != ["port"]:
            self.proc.kill()
            raise RuntimeError(f"the server did not start: {first}")
        self.port = int(first[1])
        self.seqs: list[int] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.seqs.append(int(line))

    @property
    def received(self) -> int:
        return len(self.seqs)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self._reader.join(5)


def wait_for(cond, ep=None, proc=None, timeout: float = 20.0) -> bool:
    """Poll ``cond()`` (feeding the emulated host from ``ep`` first) until it holds, the
    process ``proc`` ends, or ``timeout`` seconds pass; returns ``cond()``'s last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if ep is not None:
            ep.poll()
        if cond():
            return True
        if proc is not None and proc.poll() is not None:
            if ep is not None:
                ep.poll()
            return cond()
        time.sleep(0.005)
    return False


class HostPoller:
    """Feeds the emulated host from ``ep`` on a thread, while the device runs in this
    process; `stop` ends it and reads what is left."""

    def __init__(self, ep) -> None:
        self.ep = ep
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.ep.poll()
            time.sleep(0.002)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.ep.poll()


CAN_DRIVE_TABLE = """
[can]
interface = "virtual"
channel = "{channel}"

[[can.frames]]
name = "drive"
arbitration_id = 0x123
length = 2
safe = {{ throttle = 0.0 }}

[[can.frames.signals]]
name = "throttle"
action = 0
format = "<h"
scale = 0.01
minimum = -1.0
maximum = 1.0
"""
"""A [can] table: one frame, "drive", whose signed throttle is action 0 ({channel}: the bus)."""


def emulated_device_toml(tmp_path, port: int, actuator: str, mode: str = "32x24@100",
                         decisions: int = 0, capture: str | None = None) -> Path:
    """A device.toml: server-only frames of the emulated source at ``mode`` (or of the
    ``capture`` table's keys, TOML text) to the server on ``port``, actions to the
    ``actuator`` tables (TOML text)."""
    path = tmp_path / "device.toml"
    capture = capture or f'type = "emulated"\nmode = "{mode}"'
    path.write_text(f"""
[server]
port = {port}
[encoder]
mode = "server-only"
[capture]
{capture}
[control]
deadline_ms = 2000
decisions = {decisions}
{actuator}""")
    return path


def hid_device_toml(tmp_path, port: int, node, mode: str = "32x24@100",
                    decisions: int = 0) -> Path:
    """`emulated_device_toml` with actions as key chords on the HID node ``node``."""
    actuator = f'[actuator]\ntype = "hid"\nmapping = "chord"\nnode = "{node}"\n'
    return emulated_device_toml(tmp_path, port, actuator, mode, decisions)


def start_device(config: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """`pinfactory device run --config CONFIG` as a process of its own (``env`` added to this
    process's environment)."""
    return subprocess.Popen([sys.executable, "-m", "device.command_line", "device", "run",
                             "--config",
                             str(config)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, **(env or {})})


def exec_stop_post_argv(config: Path) -> list[str]:
    """The device unit's ExecStopPost command line as systemd runs it ($$ is systemd's
    literal $), with this interpreter and ``config``."""
    lines = UNIT.read_text().split("[Service]", 1)[1].split("\n[", 1)[0].splitlines()
    service = dict(ln.split("=", 1) for ln in lines if "=" in ln and not ln.startswith("#"))
    command = service["ExecStopPost"].replace("$$", "$")
    command = command.replace("/usr/bin/python3", sys.executable)
    command = command.replace("/etc/pinfactory/device.toml", str(config))
    return shlex.split(command)


def run_exec_stop_post(config: Path, service_result: str) -> subprocess.CompletedProcess:
    """Run the ExecStopPost command as systemd does after a stop with ``service_result``."""
    return subprocess.run(exec_stop_post_argv(config),
                          env={**os.environ, "SERVICE_RESULT": service_result},
                          capture_output=True, text=True, timeout=30)


#: The emulated displays `open_watched_emulated` opened, newest last.
OPENED: list = []


def open_watched_emulated(section):
    """The ``emulated`` capture plug-in, kept in `OPENED` so a test can unplug or switch it
    while `device run` reads it in this process."""
    from device.capture.emulated import open_emulated

    source = open_emulated(section)
    OPENED.append(source)
    return source


def chord(seq: int) -> np.ndarray:
    """Up + A + B, held: what the servers answer."""
    return np.array([1, 1, 1])
