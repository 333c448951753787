"""`pinfactory host`: real daemon and service processes, Unix-socket routing, restarts,
a clean stop, and one line per mistake in a module's info.json."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from tests.trainer.host_support import host_cli
from trainer.services.host_daemon import control
from trainer.services.host_daemon.module_packages import ManifestError, library, load_info

PING = '''
import time

def run(ctx):
    ctx.connect()
    n, replies = int(ctx.params["count"]), 0
    for i in range(n):
        ctx.send("out", {"i": i, "t": time.monotonic_ns()})
        msg = ctx.recv(5.0)
        if msg is not None and msg.port == "back" and msg.data["i"] == i:
            replies += 1
    ctx.metric({"type": "ping", "sent": n, "replies": replies})
    while not ctx.stopping.is_set():
        time.sleep(0.05)
'''
ECHO = '''
def run(ctx):
    ctx.connect()
    while not ctx.stopping.is_set():
        msg = ctx.recv(0.1)
        if msg is not None:
            ctx.send("reply", msg.data)
'''
CRASH_ONCE = '''
import sys, time

def run(ctx):
    marker = ctx.work_dir / "crashed"
    if not marker.exists():
        marker.write_text("once")
        sys.exit(3)
    while not ctx.stopping.is_set():
        time.sleep(0.05)
'''


def _module(root: Path, name: str, code: str, **info) -> Path:
    d = root / name
    d.mkdir(parents=True)
    (d / "service.py").write_text(code)
    (d / "info.json").write_text(json.dumps({"name": name, "kind": "agent",
                                             "entry": "service:run", **info}))
    return d


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(") ")[1][0] != "Z"


def _wait(cond, timeout: float = 20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    return cond()


@pytest.fixture()
def daemon(tmp_path):
    lib = tmp_path / "lib"
    _module(lib, "ping", PING, inputs=["back"], outputs=["out"], params={"count": 50})
    _module(lib, "echo", ECHO, inputs=["in"], outputs=["reply"])
    _module(lib, "crash-once", CRASH_ONCE)
    state = tmp_path / "state"
    started = host_cli("start", "--state-dir", str(state), "--modules", str(lib), "--no-console")
    assert started.returncode == 0, started.stderr
    ready = json.loads(started.stdout.splitlines()[0])
    try:
        yield state, ready
    finally:
        if (state / "control.sock").exists():
            host_cli("stop", "--state-dir", str(state))
        if _alive(ready["pid"]):
            os.kill(ready["pid"], 9)


def test_two_services_talk_through_the_router_and_stop_leaves_no_process(daemon):
    state, ready = daemon
    wiring = {"name": "pair", "nodes": [{"id": "a", "module": "ping"},
                                        {"id": "b", "module": "echo"}],
              "links": [{"from": "a.out", "to": "b.in"}, {"from": "b.reply", "to": "a.back"}]}
    control.request(state, "deploy", wiring=wiring)
    metrics = state / "metrics" / "a.jsonl"
    line = _wait(lambda: metrics.exists() and metrics.read_text().strip())
    assert json.loads(line.splitlines()[-1])["replies"] == 50
    status = control.request(state, "status")
    assert status["routes"]["a.out -> b.in"]["forwarded"] == 50
    assert status["routes"]["b.reply -> a.back"]["forwarded"] == 50
    pids = [s["pid"] for s in status["services"]]
    assert all(pids) and all(map(_alive, pids))
    text = host_cli("status", "--state-dir", str(state)).stdout
    assert "ping" in text and "echo" in text and "running" in text
    stopped = host_cli("stop", "--state-dir", str(state))
    assert stopped.returncode == 0, stopped.stderr
    assert not any(map(_alive, [ready["pid"], *pids]))
    assert not (state / "control.sock").exists()


def test_a_crashing_service_is_restarted_and_counted(daemon):
    state, _ = daemon
    control.request(state, "start", name="flaky", module="crash-once")

    def running():
        s = control.request(state, "status")["services"][0]
        return s if s["state"] == "running" and s["restarts"] == 1 else None

    svc = _wait(running)
    assert svc, control.request(state, "status")
    assert svc["last_exit"] == 3
    log = Path(svc["log"]).read_text()
    assert log.count("--- start") == 2
    pid = svc["pid"]
    assert host_cli("stop", "--state-dir", str(state)).returncode == 0
    assert not _alive(pid)


def test_a_second_daemon_is_refused_and_a_killed_daemon_orphans_no_service(daemon):
    state, ready = daemon
    again = host_cli("start", "--state-dir", str(state), "--no-console")
    assert again.returncode == 2
    assert f"a host daemon already runs for {state} (pid {ready['pid']})" in again.stderr
    control.request(state, "start", name="e", module="echo")
    pid = _wait(lambda: control.request(state, "status")["services"][0]["pid"])
    assert pid and _alive(pid)
    os.kill(ready["pid"], 9)
    assert _wait(lambda: not _alive(pid), 10), "the service outlived its daemon"


def test_bad_info_json_gives_one_line_per_mistake(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "info.json").write_text(json.dumps({
        "name": "Bad Name", "kind": "sensor", "entry": "service", "inputs": ["ok", "ok"],
        "resources": {"cpu": 0, "gpu": 1}, "colour": "red"}))
    with pytest.raises(ManifestError) as info:
        load_info(bad)
    errors = info.value.errors
    assert len(errors) == 7, errors
    assert any("kind = \"sensor\": must be one of environment, agent, shim, logger, "
               "policy-unit" in e for e in errors)
    assert any("resources.cpu = 0: must be a number in (0, 64]" in e for e in errors)
    assert any("colour = \"red\": unknown field" in e for e in errors)
    checked = host_cli("check", str(bad))
    lines = checked.stderr.strip().splitlines()
    assert checked.returncode == 2 and len(lines) == 7
    assert all(ln.startswith("pinfactory host check: error: ") for ln in lines)
    # the daemon refuses the library before it starts: one line, exit 2, nothing left running
    started = host_cli("start", "--state-dir", str(tmp_path / "s"), "--modules", str(tmp_path),
                    "--no-console")
    assert started.returncode == 2
    err = started.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pinfactory host start: error: ")
    assert "sensor" in err[0]
    assert not (tmp_path / "s" / "ready.json").exists()


def test_the_shipped_library_is_valid_and_host_check_accepts_it():
    mods = library()
    assert {"cartpole", "policy-graph", "manager", "stabiliser", "recenter", "calf-shim",
            "logger", "policy-server", "emulated-device"} <= set(mods)
    kinds = {m.kind for m in mods.values()}
    assert kinds == {"environment", "agent", "shim", "logger", "policy-unit"}
    out = host_cli("check", str(mods["cartpole"].path))
    assert out.returncode == 0 and "ok (environment cartpole" in out.stdout


def _wiring(*links: tuple[str, str], max_depth=None) -> dict:
    return {"name": "g", "max_depth": max_depth,
            "nodes": [{"id": "env", "module": "cartpole"}, {"id": "shim", "module": "calf-shim"},
                      {"id": "boss", "module": "manager"}, {"id": "stab", "module": "stabiliser"}],
            "links": [{"from": a, "to": b} for a, b in links]}


SHIMMED = (("env.observation", "shim.observation_in"), ("shim.observation_out", "boss.observation"),
           ("boss.action", "shim.action_in"), ("shim.action_out", "env.action"),
           ("boss.calls", "stab.called"))


def test_a_wiring_becomes_a_graph_config_and_routes(tmp_path):
    from trainer.library.graph.graph_config import load_config
    from trainer.services.host_daemon.wiring import plan

    p = plan(_wiring(*SHIMMED), library(), tmp_path)
    assert p.root == "boss" and [s[0] for s in p.services] == ["g", "env", "shim"]
    assert p.routes == [("env.observation", "shim.observation_in"),
                        ("shim.observation_out", "g.observation"),
                        ("g.action", "shim.action_in"), ("shim.action_out", "env.action")]
    spec = load_config(p.graph_toml).spec
    assert spec.root == "boss" and spec.units["boss"].edges == ("stab",)


@pytest.mark.parametrize(("links", "max_depth", "message"), [
    ((*SHIMMED, ("stab.calls", "boss.called")), None,
     "cycle boss -> stab -> boss has no bound: max_depth is unset"),
    ((("env.observation", "boss.observation"), ("env.observation", "stab.observation")), None,
     "exactly one root"),
    ((("env.action", "boss.observation"),), None,
     "links[0].from = 'env.action': module 'cartpole' has outputs observation"),
    ((("boss.calls", "stab.observation"),), None, "'calls' links go to 'called' inputs only"),
    (SHIMMED, 0, "max_depth = 0: expected an integer >= 1"),
])
def test_a_graph_the_engine_refuses_is_one_line(tmp_path, links, max_depth, message):
    from trainer.services.host_daemon.wiring import plan

    with pytest.raises(ValueError) as info:
        plan(_wiring(*links, max_depth=max_depth), library(), tmp_path)
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)
