"""`pinfactory device run` as a real process holding keys on an emulated /dev/hidg0: after every
kind of exit (SIGTERM, SIGINT, SIGABRT, an unhandled exception, and SIGKILL followed by the
unit's ExecStopPost) the emulated host sees every key up; a bounded run ends cleanly with
Python's fault handler on."""

import json
import signal

import numpy as np
import pytest

from device.hid.descriptors import KEYBOARD
from device.hid.emulated import EmulatedGadgetEndpoint
from device.hid.host import EmulatedHost
from device.hid.mapping import KEY_A, KEY_B, KEY_UP
from tests.device.run_support import (
    ServerThread,
    hid_device_toml,
    run_exec_stop_post,
    start_device,
)
from tests.device.run_support import wait_for as _wait

HELD = {KEY_UP, KEY_A, KEY_B}
BAD_AFTER = 40  # the exception case: the server's 40th action is out of the mapping's range


@pytest.fixture
def rig(tmp_path):
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    procs = []

    def start(answer):
        server = ServerThread(answer)
        procs.append(server)
        config = hid_device_toml(tmp_path, server.port, ep.path)
        proc = start_device(config)
        procs.append(proc)
        return proc, config

    yield start, host, ep
    for p in procs:
        if isinstance(p, ServerThread):
            p.stop()
        elif p.poll() is None:
            p.kill()
            p.wait()
    ep.close()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGABRT])
def test_a_stop_signal_releases_every_key_and_ends_by_that_signal(rig, signum):
    start, host, ep = rig
    proc, _ = start(lambda seq: np.array([1, 1, 1]))  # up + A + B, held
    assert _wait(lambda: host.keys == HELD, ep, proc), proc.communicate(timeout=5)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == -signum, err
    _wait(lambda: not host.keys, ep)
    assert host.keys == frozenset() and host.modifiers == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["decisions"] >= 1 and summary["sink"]["SENT"] >= 2


def test_an_unhandled_exception_releases_every_key_and_is_one_line(rig):
    start, host, ep = rig
    proc, _ = start(lambda seq: np.array([1, 1, 1]) if seq < BAD_AFTER else np.array([9, 0, 0]))
    assert _wait(lambda: host.keys == HELD, ep, proc)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode not in (0, None) and proc.returncode > 0
    assert err.strip().splitlines()[-1].endswith("action[0] (arrow)=9 out of range 0..4"), err
    _wait(lambda: not host.keys, ep)
    assert host.keys == frozenset()


def test_after_sigkill_the_exec_stop_post_command_releases_every_key(rig):
    start, host, ep = rig
    proc, config = start(lambda seq: np.array([1, 1, 1]))
    assert _wait(lambda: host.keys == HELD, ep, proc)
    proc.kill()
    proc.wait(10)
    ep.poll()
    assert host.keys == HELD  # nothing in the process could run: the host still holds them
    clean = run_exec_stop_post(config, "success")  # the device unit's ExecStopPost
    assert clean.returncode == 0 and clean.stdout == ""  # a clean stop released already
    ep.poll()
    assert host.keys == HELD
    release = run_exec_stop_post(config, "signal")
    assert release.returncode == 0, release.stderr
    assert f"keyboard {ep.path} (sent)" in release.stdout
    assert "abs-mouse /dev/hidg1" in release.stdout  # the gadget's other nodes, absent here
    ep.poll()
    assert host.keys == frozenset() and host.modifiers == 0


def test_a_bounded_run_with_the_fault_handler_on_ends_with_its_summary(tmp_path):
    # faulthandler holds SIGABRT from C, so the stop handlers found no Python handler to put
    # back; the run used to end with a TypeError (status 1) instead of its summary
    host = EmulatedHost()
    ep = EmulatedGadgetEndpoint(tmp_path / "hidg0", KEYBOARD, host)
    server = ServerThread(lambda seq: np.array([1, 0, 0]))
    try:
        config = hid_device_toml(tmp_path, server.port, ep.path, decisions=20)
        proc = start_device(config, env={"PYTHONFAULTHANDLER": "1"})
        _wait(lambda: proc.poll() is not None, ep, proc, timeout=60)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["decisions"] == 20
        assert "Traceback" not in err
    finally:
        server.stop()
        ep.close()
