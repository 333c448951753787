"""The NEXUS hub: `pinfactory nexus` start/stop with its one ready line, a 3-node cluster with
a device and a server on different nodes, bad input in one line, and no orphaned node."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from bridge import Data, Vector
from bridge.nats_transport import connect_nats
from device.command_line import main
from tests.trainer.nexus_support import NEEDS_NATS, Chord, NexusServerThread, endpoint, make_hub

pytestmark = NEEDS_NATS


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_a_three_node_cluster_serves_a_device_and_a_server_on_different_nodes(tmp_path):
    hub = make_hub(tmp_path / "hub", nodes=3)
    with hub:
        ready = hub.ready_record()
        assert len(ready["nodes"]) == 3 and len(set(hub.urls)) == 3
        server_node, device_node = hub.urls[2], hub.urls[0]
        with NexusServerThread(endpoint(hub, "desk", [server_node]), Chord()) as server:
            async def ask():
                device = await connect_nats(endpoint(hub, "pi-01", [device_node]),
                                            device_id="pi-01")
                try:
                    return [list((await device.request(Data(0, i, Vector([i])), timeout=3))
                                 .value) for i in range(20)]
                finally:
                    await device.close()

            assert asyncio.run(ask()) == [[1, 1, 1]] * 20
            assert server.handler.answered == 20
        pids = [n["pid"] for n in hub.nodes]
    assert not any(_alive(pid) for pid in pids)


def _start_cli(config, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "device.command_line", "nexus", "start",
                             "--config", str(config), *extra], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_nexus_start_prints_one_ready_line_and_leaves_no_node_behind(tmp_path, capsys):
    config = tmp_path / "hub.toml"
    config.write_text(f'[hub]\ndir = "{tmp_path / "hub"}"\nport = 0\ncluster_port = 0\n'
                      'monitor_port = 0\nnodes = 2\n')
    assert main(["nexus", "add-device", "pi-01", "--config", str(config)]) == 0
    assert "pi-01.nk" in capsys.readouterr().out
    assert main(["nexus", "add-device", "pi-01", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "user 'pi-01' exists" in err

    proc = _start_cli(config, "--until-eof")  # stops when stdin closes
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready" and len(ready["nodes"]) == 2
        assert ready["devices"] == ["pi-01"]
        pids = [n["pid"] for n in ready["nodes"]]
        assert all(_alive(pid) for pid in pids)
        proc.stdin.close()
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not any(_alive(pid) for pid in pids)

    proc = _start_cli(config)  # killed outright: its nodes follow it (parent-death signal)
    try:
        ready = json.loads(proc.stdout.readline())
        pids = [n["pid"] for n in ready["nodes"]]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in pids)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("text, message", [
    ("[hub]\nnodes = 30\n", "[hub] nodes = 30: expected an integer 1..9"),
    ("[hub]\nprot = 1\n", "prot"),
])
def test_a_bad_hub_config_is_one_line(tmp_path, capsys, text, message):
    config = tmp_path / "hub.toml"
    config.write_text(text)
    assert main(["nexus", "start", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_a_port_in_use_fails_the_start_and_stops_the_other_nodes(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        hub = make_hub(tmp_path / "hub")
        hub.config.port = port
        with pytest.raises(RuntimeError, match="node 0 exited.*before it was ready"):
            hub.start(timeout_s=10)
        assert not hub.running


def test_serve_through_the_hub_refuses_bad_options_and_an_unreachable_hub_in_one_line(
        tmp_path, capsys):
    from tests.trainer.graph_helpers import GRAPH
    from trainer.services.nexus.hub import free_port, new_seed

    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    seed = tmp_path / "desk.nk"
    seed.write_text(new_seed()[0] + "\n")
    seed.chmod(0o600)
    base = ["serve", str(graph), "--handler", "graph", "--units", "r"]
    cases = [
        (["--nexus", "hub:4222", "--nexus-seed", str(seed)],
         "hub url = 'hub:4222': expected nats://HOST:PORT or tls://HOST:PORT"),
        (["--nexus", "nats://127.0.0.1:4222"], "--nexus needs --nexus-seed"),
        (["--nexus", "nats://127.0.0.1:4222", "--nexus-seed", str(seed), "--keys", "k.json"],
         "--keys: not with --nexus"),
        (["--nexus", "nats://127.0.0.1:4222", "--nexus-seed", str(seed), "--policy", "a.b"],
         "--policy = 'a.b': must be 1..64 characters"),
        (["--nexus", f"nats://127.0.0.1:{free_port()}", "--nexus-seed", str(seed)],
         "unreachable as 'server-default': [Errno 111]"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
