"""A device behind NAT: in a network namespace that reaches only the hub, it is served by a
`pinfactory serve --nexus` process in another namespace that it cannot reach directly."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.trainer.graph_helpers import GRAPH
from tests.trainer.nexus_support import NEEDS_NATS, ROOT, make_hub
from trainer.library.serve.launcher import ServerProcess, serve_command

pytestmark = NEEDS_NATS

DEVICE = """
import asyncio, json, socket, sys
import numpy as np
from bridge import Data, Vector
from bridge.nats_transport import NexusEndpoint, connect_nats

async def main(url, seed, server):
    try:  # the policy server directly: no route from here
        socket.create_connection((server, 7600), timeout=2).close()
        direct = "reachable"
    except OSError as exc:
        direct = exc.strerror or str(exc)
    conn = await connect_nats(NexusEndpoint((url,), "default", seed), device_id="pi-01")
    values = [list((await conn.request(Data(1, i, Vector([i])), timeout=5)).value)
              for i in range(10)]
    await conn.close()
    print(json.dumps({"direct": direct, "values": [[int(v) for v in x] for x in values]}))

asyncio.run(main(*sys.argv[1:]))
"""


def test_a_device_behind_nat_is_served_from_another_network(tmp_path, monkeypatch):
    from trainer.services.nexus.nat_netns import HubNetns, NetnsUnavailable

    monkeypatch.chdir(ROOT)  # the graph's unit entries live in the tests package
    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    net = HubNetns()
    try:
        net.create()
    except NetnsUnavailable as exc:
        pytest.skip(f"network namespaces are not permitted here: {exc}")
    try:
        hub = make_hub(tmp_path / "hub")
        hub.config.host = "0.0.0.0"
        hub.config.port, hub.config.monitor_port = 4222, 8222
        hub.wrap = lambda argv: net.exec_in("hub", argv)
        with hub:
            url = f"nats://{net.hub_address('server')}:4222"
            cmd = net.exec_in("server", serve_command(
                "graph", graph, "--units", "r", "--nexus", url, "--nexus-seed",
                str(hub.seeds["desk"])))
            with ServerProcess(cmd, timeout_s=120, name="server in its namespace"):
                device = subprocess.run(net.exec_in("device", [
                    sys.executable, "-c", DEVICE, f"nats://{net.hub_address('device')}:4222",
                    str(hub.seeds["pi-01"]), net.address("server")]),
                    capture_output=True, text=True, timeout=60, cwd=ROOT)
    finally:
        net.close()
    assert device.returncode == 0, device.stderr[-2000:]
    result = json.loads(device.stdout.strip().splitlines()[-1])
    assert result["direct"] != "reachable" and "unreachable" in result["direct"].lower()
    assert result["values"] == [[0, i % 3] for i in range(10)]
