"""Policy servers and devices through the hub: `device run` served over NATS end to end, and
two `pinfactory serve --nexus` processes in one queue group, one killed mid-load: its
in-flight requests time out and are counted, the other keeps serving, nothing is lost."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time

from bridge import Data, Vector
from bridge.nats_transport import connect_nats
from tests.device.run_support import emulated_device_toml, start_device
from tests.trainer.graph_helpers import GRAPH
from tests.trainer.nexus_support import (
    NEEDS_NATS,
    ROOT,
    Chord,
    NexusServerThread,
    endpoint,
    make_hub,
)
from trainer.library.serve.launcher import ServerProcess, serve_command

pytestmark = NEEDS_NATS


def nexus_device_toml(tmp_path, hub, decisions: int):
    """An emulated `device run` config whose [server] goes through the hub as pi-01."""
    ca = f'hub_ca_file = "{hub.ca_file}"\n' if hub.ca_file else ""
    config = emulated_device_toml(tmp_path, 7600, '[actuator]\ntype = "log"\n',
                                  decisions=decisions)
    text = config.read_text().replace("[server]\nport = 7600\n", (
        f'[server]\ntransport = "nexus"\nhub = "{hub.url}"\ndevice_id = "pi-01"\n'
        f'hub_seed_file = "{hub.seeds["pi-01"]}"\n{ca}'))
    config.write_text(text)
    return config


def test_device_run_is_served_through_the_hub_over_tls(tmp_path):
    hub = make_hub(tmp_path / "hub", tls=True)
    with hub, NexusServerThread(endpoint(hub, "desk"), Chord()) as server:
        proc = start_device(nexus_device_toml(tmp_path, hub, decisions=30))
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["decisions"] == 30 and summary["actions"] == 30, summary
        assert summary["timeouts"] == summary["disconnected"] == 0
        assert server.handler.answered == 30


def test_without_the_hub_the_run_loop_says_so_once_a_try_and_falls_back(tmp_path, caplog):
    from device.config import load_device_config
    from device.run_command import build_runtime

    hub = make_hub(tmp_path / "hub")
    hub.nodes = [{"client": 1}]  # never started: nobody listens on port 1
    runtime = build_runtime(load_device_config(nexus_device_toml(tmp_path, hub, decisions=5)))

    async def run():
        try:
            await runtime.run(decisions=5)
            await asyncio.sleep(1.5)  # the first try fails after two connection attempts
        finally:
            await runtime.close()

    asyncio.run(run())
    runtime.source.close()
    assert runtime.stats.decisions == 5 and runtime.stats.disconnected == 5
    lines = [r.getMessage() for r in caplog.records if "unreachable" in r.getMessage()]
    assert lines and "hub nats://127.0.0.1:1 unreachable as 'pi-01': " in lines[0]
    assert "Connect call failed" in lines[0] and "\n" not in lines[0]


def test_a_killed_server_of_the_queue_group_costs_only_its_in_flight_requests(tmp_path,
                                                                               monkeypatch):
    monkeypatch.chdir(ROOT)  # the graph's unit entries live in the tests package
    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    hub = make_hub(tmp_path / "hub", nodes=3, servers=("desk-a", "desk-b"))
    with hub:
        def server(name: str, node: int) -> ServerProcess:
            return ServerProcess(serve_command(
                "graph", graph, "--units", "r", "--nexus", hub.urls[node], "--nexus-seed",
                str(hub.seeds[name])), timeout_s=120, name=name)

        with server("desk-a", 1) as a, server("desk-b", 2) as b:
            assert a.ready["transport"] == "nexus" and a.ready["queue"] == "pinfactory-default"
            assert b.ready["subject"] == "pinfactory.default.*"
            outcomes = asyncio.run(_load_with_a_failure(hub, a))
    sent, answered, timed_out, late = outcomes
    assert answered + timed_out == sent  # every request is counted once
    assert timed_out >= 1  # the requests the hung server held
    assert late == 0, "every request sent after the kill was answered"
    assert answered >= sent - 40


async def _load_with_a_failure(hub, victim: ServerProcess) -> tuple[int, int, int, int]:
    """50 requests/s for 3 s from a device on node 0; at 1 s the victim hangs (SIGSTOP) and
    at 1.3 s it is killed. Returns (sent, answered, timed out, timed out after the kill)."""
    device = await connect_nats(endpoint(hub, "pi-01", [hub.urls[0]]), device_id="pi-01")
    results: list[tuple[float, bool]] = []

    async def ask(seq: int, t: float) -> None:
        try:
            value = (await device.request(Data(1, seq, Vector([seq])), timeout=1.0)).value
            assert list(value) == [0, seq % 3]
            results.append((t, True))
        except TimeoutError:
            results.append((t, False))

    tasks = []
    t0 = time.monotonic()
    stopped = killed = None
    try:
        for seq in range(150):
            now = time.monotonic() - t0
            if stopped is None and now >= 1.0:
                os.kill(victim.pid, signal.SIGSTOP)
                stopped = now
            if killed is None and now >= 1.3:
                os.kill(victim.pid, signal.SIGKILL)
                killed = now + 0.2  # the hub drops its subscription once the socket closes
            tasks.append(asyncio.ensure_future(ask(seq, now)))
            await asyncio.sleep(max(0.0, t0 + (seq + 1) * 0.02 - time.monotonic()))
        await asyncio.gather(*tasks)
    finally:
        await device.close()
    answered = sum(ok for _, ok in results)
    late = sum(1 for t, ok in results if not ok and killed is not None and t > killed)
    return len(results), answered, len(results) - answered, late
