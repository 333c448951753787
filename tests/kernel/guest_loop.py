"""In the guest: the whole device loop on real drivers (run by tests/kernel/in_guest.py).

vivid's HDMI input -> the V4L2 source -> the GL encoder (Mesa llvmpipe in the guest) -> the
bridge over the gadget's NCM link -> ``pinfactory serve`` on the host end -> the action as a
keyboard report on /dev/hidg0 -> the host side's evdev. The device end of the link is in its
own network namespace, so every decision crosses the USB link. The run directory, bundle, keys
and device config were made on the build machine before the boot (tests/kernel/conftest.py)
and sit in the shared output folder, under ``loop/``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tests.kernel.guest_gadget import (
    EV_KEY,
    firmware,
    gadget_net,
    input_devices,
    net_by_driver,
    read_events,
    sh,
    wait_for,
)

PINFACTORY = str(Path(sys.executable).with_name("pinfactory"))


class KeyWatcher:
    """Collects every EV_KEY event of every gadget input device, from a thread."""

    def __init__(self) -> None:
        self.events: list[tuple[int, int, int]] = []
        self._fds = [os.open(n, os.O_RDONLY | os.O_NONBLOCK) for n in input_devices()]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for fd in self._fds:
                self.events += [e for e in read_events(fd, 0.02, 0.5) if e[0] == EV_KEY]

    def presses(self) -> int:
        return sum(1 for e in self.events if e[2] == 1)

    def held(self) -> list[int]:
        """Key codes whose last event was a press (or an autorepeat)."""
        last: dict[int, int] = {}
        for _, code, value in self.events:
            last[code] = value
        return sorted(code for code, value in last.items() if value != 0)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for fd in self._fds:
            os.close(fd)


def device_run(config: Path, *, stop_when: Any = None,
               sig: int = signal.SIGTERM) -> tuple[int, dict | None, str]:
    """`pinfactory device run` in the device's namespace; signalled `sig` once `stop_when()`
    is true (at most 180 s in) when given."""
    proc = subprocess.Popen(["ip", "netns", "exec", "pfdev", PINFACTORY, "device", "run",
                             "--config", str(config)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    if stop_when is not None:
        start = time.monotonic()
        while not stop_when() and time.monotonic() - start < 180:
            time.sleep(0.05)
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    summary = None
    for line in out.splitlines():
        if line.startswith("{"):
            summary = json.loads(line)
    return proc.returncode, summary, err[-3000:]


def prepare_loop(python: Path, loop: Path) -> None:
    """What :func:`check` needs, made on the build machine before the boot (torch is fast
    there): a small CartPole run, its bundle for the Pi, a key store and device configs that
    read vivid and write the gadget's keyboard. RuntimeError names a step that failed."""
    pinfactory = str(python.with_name("pinfactory"))
    loop.mkdir()

    def run(*argv: str) -> None:
        done = subprocess.run([pinfactory, *argv], cwd=loop, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"preparing the guest's loop: pinfactory {' '.join(argv)}: "
                               f"{done.stderr.strip()[-500:]}")

    run("train", "--algo", "ppo", "--task", "cartpole", "--encoder", "miniconv-4",
        "--steps", "64", "--out", "run")
    run("export", "run", "--profile", "pi-zero-2w", "--out", "bundle")
    run("keys", "new", "--device", "pi-01", "--out", "keys.json", "--device-key-file",
        "device.key")
    for name, decisions in (("device.toml", 60), ("hold.toml", 0)):
        run("device", "init-config", "--out", name, "--server", "192.168.7.1:7600",
            "--device-id", "pi-01", "--key-file", str(loop / "device.key"), "--bundle",
            str(loop / "bundle"), "--actuator", "hid", "--decisions", str(decisions))
        path = loop / name
        text = path.read_text().replace('device = "/dev/pinfactory/capture"',
                                        'device = "/dev/video0"')
        # the guest runs under TCG: a decision's budget is a few times a Pi's
        text = text.replace("# deadline_ms = 100.0", "deadline_ms = 300.0")
        if decisions == 0:  # taps held 1 s, so a signal always lands with a key down
            text = text.replace('type = "hid"\n', 'type = "hid"\ntap_ms = 1000.0\n')
        path.write_text(text)


_server: subprocess.Popen | None = None


def prestart() -> subprocess.Popen:
    """Start `pinfactory serve` on the host end before the other checks run: its torch import
    takes a minute or more under TCG. It listens on every address (with the key store), so it
    answers on 192.168.7.1 once the NCM link has that address; the device, in its own
    namespace, reaches it only over the link."""
    global _server
    loop = Path(os.environ["PF_GUEST_OUT"], "loop")
    _server = subprocess.Popen([PINFACTORY, "serve", str(loop / "run"), "--host", "0.0.0.0",
                                "--port", "7600", "--keys", str(loop / "keys.json")],
                               stdout=subprocess.PIPE, stderr=(loop / "serve.log").open("w"),
                               text=True)
    return _server


def check(results: dict[str, Any]) -> None:
    """Set the gadget and link up, serve, run the device loop; record what arrived."""
    loop = Path(os.environ["PF_GUEST_OUT"], "loop")
    done = firmware("setup", loop / "device.toml")
    results["setup"] = [done.returncode, done.stderr.strip()]
    wait_for(lambda: len(input_devices()) >= 3, 20, "the gadget's input devices")
    device_if = wait_for(gadget_net, 10, "the gadget's usb0")[0]
    host_if = wait_for(lambda: net_by_driver("cdc_ncm"), 10, "the host's cdc_ncm")[0]
    if "pfdev" not in sh("ip", "netns", "list"):
        sh("ip", "netns", "add", "pfdev")
    sh("ip", "link", "set", device_if, "netns", "pfdev")
    sh("ip", "-n", "pfdev", "addr", "add", "192.168.7.2/24", "dev", device_if)
    sh("ip", "-n", "pfdev", "link", "set", device_if, "up")
    sh("ip", "-n", "pfdev", "link", "set", "lo", "up")
    sh("ip", "addr", "add", "192.168.7.1/24", "dev", host_if)
    sh("ip", "link", "set", host_if, "up")

    t0 = time.monotonic()
    server = _server or prestart()
    ready = json.loads(server.stdout.readline() or "{}")
    results["serve_ready"] = ready.get("event") == "ready"
    results["serve_wait_s"] = time.monotonic() - t0
    try:
        watcher = KeyWatcher()
        rc, summary, err = device_run(loop / "device.toml")
        time.sleep(0.5)
        results["run"] = [rc, err if rc else ""]
        results["summary"] = summary
        results["key_events"] = len(watcher.events)
        results["key_presses"] = sum(1 for e in watcher.events if e[2] == 1)
        results["held_after_run"] = watcher.held()

        # SIGTERM mid-run: `device run` releases its keys itself
        watcher.events.clear()
        # signalled in the middle of a tap, with a key held on the host
        rc, summary, err = device_run(loop / "hold.toml",
                                      stop_when=lambda: watcher.presses() >= 5
                                      and watcher.held() != [])
        time.sleep(0.5)
        results["sigterm"] = [rc, (summary or {}).get("decisions"), err if rc else ""]
        results["held_after_sigterm"] = watcher.held()
        # SIGKILL mid-run: the unit's ExecStopPost command releases them
        watcher.events.clear()
        rc, _, _ = device_run(loop / "hold.toml", sig=signal.SIGKILL,
                              stop_when=lambda: watcher.presses() >= 5
                              and watcher.held() != [])
        results["held_at_sigkill"] = watcher.held()
        done = subprocess.run([sys.executable, "-m", "device.hid.release", "--config",
                               str(loop / "hold.toml")], capture_output=True, text=True)
        time.sleep(0.5)
        results["release"] = [done.returncode, done.stdout.strip(), done.stderr.strip()]
        results["held_after_sigkill_release"] = watcher.held()
        watcher.stop()
    finally:
        server.terminate()
        server.wait(30)
    firmware("teardown", loop / "device.toml")
