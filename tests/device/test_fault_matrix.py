"""The fault matrix of `pinfactory device run`: one test per fault, each against a real policy
server on loopback and the emulated USB host (device/hid/host.py decodes every HID report the
device writes, as the host kernel does).

After each fault: no key is held on the host, no report is lost without being counted (the run
summary's ``decisions = actions + timeouts + disconnected + interrupted``, the host received
exactly the reports the sink counts as sent, and the server answered no DATA the device did
not count), and, for the faults a device lives through, decisions go on after the fault.

Where each runs:

- SIGTERM, SIGKILL (then the unit's ExecStopPost), SIGABRT and the policy-server restart:
  `device run` as a process of its own, the signals sent to it; the restarted server is a
  process too, killed and started again on the same port.
- Capture unplug and replug, the capture mode change and CAN bus-off: `device run` in this
  process (`device.command_line.main`), as a subprocess has no handle on its emulated display's
  cable or mode, and python-can's virtual bus reaches only buses in the same process.
"""

from __future__ import annotations

import json
import signal
import threading
import time
import uuid
from dataclasses import dataclass, field

import pytest

from device.actuate import ActionSink
from device.capture import source as capture
from device.command_line import main
from device.hid.descriptors import KEYBOARD
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.host import EmulatedHost
from device.hid.mapping import KEY_A, KEY_B, KEY_UP
from tests.device import run_support
from tests.device.run_support import (
    HostPoller,
    ServerProcess,
    ServerThread,
    chord,
    hid_device_toml,
    run_exec_stop_post,
    start_device,
    wait_for,
)

HELD = {KEY_UP, KEY_A, KEY_B}
DECISIONS = 60  # the in-process runs: 10 before the fault, the rest after it


@dataclass
class Outcome:
    """What a fault case saw: the run summary (None after SIGKILL), DATA the server(s)
    answered, and the decisions made after the fault."""

    summary: dict | None
    answered: int
    after_fault: int | None  # None: a fault that ends the run
    notes: dict = field(default_factory=dict)


@pytest.fixture
def host(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    yield host, ep
    ep.close()


def _summary(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def _in_process(args: list[str], capsys) -> dict:
    assert main(["device", "run", *args]) == 0
    return _summary(capsys.readouterr().out)


def _slow_chord(seq: int):
    time.sleep(0.02)  # most of each decision is spent awaiting the answer: a stop lands there
    return chord(seq)


def _after_signal(signum, tmp_path, host, capsys, answer=chord) -> Outcome:
    h, ep = host
    server = ServerThread(answer)
    proc = start_device(hid_device_toml(tmp_path, server.port, ep.path))
    try:
        assert wait_for(lambda: h.keys == HELD and server.received >= 10, ep, proc), \
            proc.communicate(timeout=5)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        server.stop()
    assert proc.returncode == -signum, err
    wait_for(lambda: not h.keys, ep, timeout=2)
    return Outcome(_summary(out), server.received, None)


def sigterm(tmp_path, host, capsys, monkeypatch) -> Outcome:
    return _after_signal(signal.SIGTERM, tmp_path, host, capsys)


def sigabrt(tmp_path, host, capsys, monkeypatch) -> Outcome:
    return _after_signal(signal.SIGABRT, tmp_path, host, capsys, _slow_chord)


def sigkill(tmp_path, host, capsys, monkeypatch) -> Outcome:
    h, ep = host
    server = ServerThread(chord)
    config = hid_device_toml(tmp_path, server.port, ep.path)
    proc = start_device(config)
    try:
        assert wait_for(lambda: h.keys == HELD and server.received >= 10, ep, proc)
        proc.kill()
        proc.wait(10)
    finally:
        server.stop()
    ep.poll()
    assert h.keys == HELD  # nothing in the process could run
    release = run_exec_stop_post(config, "signal")
    assert release.returncode == 0 and f"keyboard {ep.path} (sent)" in release.stdout, \
        release.stderr
    ep.poll()
    return Outcome(None, server.received, None, {"reports_before_release": h.reports - 1})


def server_restart(tmp_path, host, capsys, monkeypatch) -> Outcome:
    h, ep = host
    first = ServerProcess()
    proc = start_device(hid_device_toml(tmp_path, first.port, ep.path))
    second = None
    try:
        assert wait_for(lambda: h.keys == HELD and first.received >= 10, ep, proc)
        first.kill()  # the server dies: the kernel closes its end of the connection
        time.sleep(0.3)  # the gap: the device decides on its own (fallback "hold")
        ep.poll()
        assert h.keys == HELD
        second = ServerProcess(first.port)  # back on the same port
        assert wait_for(lambda: second.received >= 20, ep, proc), proc.communicate(timeout=5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        first.kill()
        if second is not None:
            second.kill()
    assert proc.returncode == -signal.SIGTERM, err
    wait_for(lambda: not h.keys, ep, timeout=2)
    summary = _summary(out)
    assert summary["reconnects"] == 1 and summary["disconnected"] >= 1, summary
    assert second.seqs[0] > first.seqs[-1]  # one sequence across the restart
    return Outcome(summary, first.received + second.received, second.received,
                   {"lost_in_flight": 1})  # the DATA the dying server read, never answered


def _in_process_hid(tmp_path, host, capsys, monkeypatch, fault) -> tuple[Outcome, ServerThread]:
    """`device run` in this process on a watched emulated display; ``fault(display, server)``
    runs on a thread once the server has answered 10 DATA and returns the server's count
    when the fault was over."""
    h, ep = host
    monkeypatch.setitem(capture.SOURCES, "emulated",
                        "tests.device.run_support:open_watched_emulated")
    run_support.OPENED.clear()
    server = ServerThread(chord)
    done: dict = {}

    def inject() -> None:
        try:
            assert wait_for(lambda: run_support.OPENED and server.received >= 10, timeout=20)
            done["at"] = fault(run_support.OPENED[-1], server)
        except BaseException as exc:  # reported by the test thread
            done["error"] = exc

    poller = HostPoller(ep)
    injector = threading.Thread(target=inject, daemon=True)
    injector.start()
    try:
        config = hid_device_toml(tmp_path, server.port, ep.path, decisions=DECISIONS)
        summary = _in_process(["--config", str(config)], capsys)
        injector.join(10)
    finally:
        poller.stop()
        server.stop()
    if "error" in done:
        raise done["error"]
    return Outcome(summary, server.received, server.received - done["at"]), server


def capture_unplug_replug(tmp_path, host, capsys, monkeypatch) -> Outcome:
    h, _ = host

    def fault(display, server):
        display.unplug()
        time.sleep(0.1)  # the decision in progress at the unplug, if any, is over
        during = server.received
        time.sleep(0.25)
        gap = server.received - during
        held = (h.keys, h.modifiers, h.buttons)  # no picture: nothing stays held meanwhile
        display.plug()
        assert gap == 0, f"{gap} decisions without a signal"
        assert held == (frozenset(), 0, 0), f"held without a signal: {held}"
        return server.received

    outcome, _ = _in_process_hid(tmp_path, host, capsys, monkeypatch, fault)
    assert outcome.summary["no_signal"] >= 10
    return outcome


def capture_mode_change(tmp_path, host, capsys, monkeypatch) -> Outcome:
    def fault(display, server):
        display.mode = "64x48@100"
        return server.received

    outcome, server = _in_process_hid(tmp_path, host, capsys, monkeypatch, fault)
    assert outcome.summary["mode_changes"] == 1
    first_new = server.shapes.index((48, 64, 4))
    assert set(server.shapes[:first_new]) == {(24, 32, 4)}
    assert set(server.shapes[first_new:]) == {(48, 64, 4)}  # never a frame of the old mode
    return outcome


def can_bus_off(tmp_path, host, capsys, monkeypatch) -> Outcome:
    from tests.device.test_device_run_can import BUS_OFF_AFTER, Peer
    from tests.device.test_device_run_can import _config as can_device_toml

    channel = f"pf-matrix-{uuid.uuid4().hex}"
    server = ServerThread(lambda seq: [0.25])
    peer = Peer(channel)
    try:
        config = can_device_toml(tmp_path, server.port, channel)
        summary = _in_process(["--config", str(config), "--decisions", str(DECISIONS)], capsys)
    finally:
        server.stop()
        peer.stop()
    sink = summary["sink"]
    assert sink["bus_off_events"] == 1 and sink["recoveries"] == 1
    # every action is a frame sent or one counted as not sent while the bus was off
    assert sink["sent"] + sink["not_sent_bus_off"] + sink["errors"] == summary["actions"]
    assert peer.after[-1] == bytes(2)  # nothing held: the neutral command last
    assert len(peer.before) - 1 + len(peer.after) == sink["sent"] + sink["safe_sent"] + 1
    assert len(peer.before) - 1 == BUS_OFF_AFTER
    return Outcome(summary, server.received, len(peer.after) - 1, {"hid": False})


FAULTS = [sigterm, sigkill, sigabrt, capture_unplug_replug, capture_mode_change,
          server_restart, can_bus_off]


@pytest.mark.parametrize("fault", FAULTS, ids=[f.__name__ for f in FAULTS])
def test_device_run_through_a_fault(fault, tmp_path, host, capsys, monkeypatch):
    h, _ = host
    outcome = fault(tmp_path, host, capsys, monkeypatch)
    # no key held on the host
    assert h.keys == frozenset() and h.modifiers == 0 and h.buttons == 0
    summary = outcome.summary
    if summary is not None:
        # every decision counted once by its outcome
        counted = (summary["actions"] + summary["timeouts"] + summary["disconnected"]
                   + summary["interrupted"])
        assert summary["decisions"] == counted, summary
        # every DATA answered is an action, a late answer or one cut short by the stop
        in_flight = outcome.notes.get("lost_in_flight", 0)
        assert summary["actions"] <= outcome.answered
        assert outcome.answered <= (summary["actions"] + summary["timeouts"]
                                    + summary["interrupted"] + in_flight), (outcome, summary)
        if outcome.notes.get("hid", True):
            # the host received exactly the reports the sink counts as sent, none dropped
            assert h.reports == summary["sink"].get("SENT", 0) and h.reports >= 2, summary
            assert set(summary["sink"]) <= {"SENT"}, summary
    else:  # SIGKILL: no summary; every answer reached the host but the one the kill cut off
        before = outcome.notes["reports_before_release"]
        assert before <= outcome.answered <= before + 1, outcome
    if outcome.after_fault is not None:  # a fault the device lives through: still serving
        assert outcome.after_fault >= 20, outcome


def test_a_decision_cut_short_while_awaiting_its_answer_is_counted_as_interrupted():
    import asyncio
    import functools

    from bridge import connect_tcp
    from device.capture.emulated import EmulatedDisplayPort
    from device.capture.source import DisplayMode, TestPattern
    from device.runtime import DeviceRuntime

    answer = threading.Event()
    server = ServerThread(lambda seq: (answer.wait(10), 1)[1])
    sent: list = []

    async def run() -> DeviceRuntime:
        source = EmulatedDisplayPort(TestPattern(32, 24), DisplayMode(32, 24), realtime=False)
        runtime = DeviceRuntime(source, None, sent.append,
                                functools.partial(connect_tcp, "127.0.0.1", server.port,
                                                  device_id="pi-01", key=None),
                                deadline_s=5.0)
        await runtime.connect_first()
        step = asyncio.ensure_future(runtime.step())
        while server.received == 0:
            await asyncio.sleep(0.005)
        step.cancel()  # what a stop signal does to the run loop's task
        with pytest.raises(asyncio.CancelledError):
            await step
        answer.set()
        await runtime.close()
        return runtime

    try:
        runtime = asyncio.run(run())
    finally:
        answer.set()
        server.stop()
    summary = runtime.stats.summary()
    assert summary["decisions"] == 1 and summary["interrupted"] == 1
    assert summary["actions"] == summary["timeouts"] == summary["disconnected"] == 0
    assert sent == []  # a decision cut short acts on nothing


class SignalMidSend(ActionSink):
    """A sink that is sent SIGTERM in the middle of its 5th send (after acting, before its
    count), as systemd's stop can land while a report is being written."""

    name = "signal-mid-send"

    def __init__(self, cfg=None) -> None:
        self.calls = self.counted = 0

    def send(self, action) -> None:
        import os

        self.calls += 1
        if self.calls == 5:
            os.kill(os.getpid(), signal.SIGTERM)  # its handler runs before the next line
        self.counted += 1

    def counters(self) -> dict:
        return {"calls": self.calls, "counted": self.counted}


STOP_MID_SEND = """
import sys
from device.actuate import register_sink
from device.run_command import run_device
register_sink("log", "tests.device.test_fault_matrix:SignalMidSend")
run_device(sys.argv[1])
"""


def test_a_stop_signal_mid_send_lets_the_decision_finish_and_stops_at_the_next_await(tmp_path):
    import subprocess
    import sys

    server = ServerThread(chord)
    config = tmp_path / "device.toml"
    config.write_text(f"""
[server]
port = {server.port}
[encoder]
mode = "server-only"
[capture]
type = "emulated"
mode = "32x24@100"
[control]
deadline_ms = 2000
[actuator]
type = "log"
""")
    try:
        proc = subprocess.run([sys.executable, "-c", STOP_MID_SEND, str(config)],
                              capture_output=True, text=True, timeout=30)
    finally:
        server.stop()
    assert proc.returncode == -signal.SIGTERM, proc.stderr
    summary = _summary(proc.stdout)
    assert summary["sink"] == {"calls": 5, "counted": 5}  # the send was not cut in two
    assert summary["decisions"] == summary["actions"] == 5 and summary["interrupted"] == 0


class HangOnThirdSend(ActionSink):
    """A sink whose 3rd send never returns (a wedged driver): says so on stderr, then waits."""

    name = "hang"

    def __init__(self, cfg=None) -> None:
        self.calls = self.releases = 0

    def send(self, action) -> None:
        import sys

        self.calls += 1
        if self.calls == 3:
            print("hung", file=sys.stderr, flush=True)
            while True:
                time.sleep(0.01)

    def release_all(self) -> None:
        self.releases += 1

    def counters(self) -> dict:
        return {"calls": self.calls, "releases": self.releases}


def test_a_second_stop_signal_unwinds_a_loop_that_never_reaches_an_await(tmp_path):
    import subprocess
    import sys

    server = ServerThread(chord)
    config = tmp_path / "device.toml"
    config.write_text(f"""
[server]
port = {server.port}
[encoder]
mode = "server-only"
[capture]
type = "emulated"
mode = "32x24@100"
[actuator]
type = "log"
""")
    script = STOP_MID_SEND.replace("SignalMidSend", "HangOnThirdSend")
    proc = subprocess.Popen([sys.executable, "-c", script, str(config)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr.readline().strip() == "hung"
        proc.send_signal(signal.SIGTERM)  # released at once; the cancel never lands
        time.sleep(0.2)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        server.stop()
    assert proc.returncode == -signal.SIGTERM, err
    summary = _summary(out)
    assert summary["sink"]["calls"] == 3 and summary["sink"]["releases"] >= 2


def test_device_run_through_20_server_restarts_and_20_capture_unplugs(tmp_path):
    """The long case of the matrix, short: one `device run` process (server-only frames of an
    emulated display it is told to unplug and replug) through 20 kills and restarts of the
    server on the same port and 20 unplugs, alternating, with the matrix's accounting after
    all of them. The long case (1,000 of each, and its memory) is a benchmark:
    `python -m bench.soak --faults`."""
    from bench.soak import fault_identity, fault_run

    res = fault_run(tmp_path, 20, 20, gap_s=0.1, deadline=time.monotonic() + 55)
    s = res["summary"]
    assert (res["restarts"], res["unplugs"]) == (20, 20), res["violations"]
    # in every gap: the chord held on the fallback while the server was away, nothing held
    # and no decision made without a picture, and decisions again after each fault
    assert res["violations"] == []
    assert s["decisions"] == s["actions"] + s["timeouts"] + s["disconnected"] + s["interrupted"]
    # every DATA answered is an action, a late answer, one cut short by the stop, or the one
    # in flight when a server died (at most one per restart)
    assert s["actions"] <= res["answered"] <= (s["actions"] + s["timeouts"] + s["interrupted"]
                                               + res["restarts"]), (res["answered"], s)
    assert res["host_reports"] == s["sink"]["SENT"] and set(s["sink"]) <= {"SENT"}, s
    assert s["reconnects"] == 20 and s["no_signal"] >= 20, s
    assert res["held_at_end"] == (frozenset(), 0, 0)
    assert fault_identity(res) == []
