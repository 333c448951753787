"""One launcher, one ready signal: real server processes, ready, failing early, silent, and
`pinfactory serve` itself in each of its stop modes."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge import Data, RemoteError, Vector, connect_tcp
from tests.trainer.graph_helpers import GRAPH
from trainer.library.serve.launcher import ServerProcess, ServerStartError, serve_command

ROOT = Path(__file__).resolve().parents[2]

READY_SCRIPT = """
import socket, sys, time
from trainer.library.serve.launcher import announce_ready
sock = socket.socket()
sock.bind(("127.0.0.1", 0))
print("starting up")  # other lines before the ready line are skipped
announce_ready("tcp", sock.getsockname(), handler="test")
sys.stdin.read()
"""



def test_the_ready_line_gives_the_address_and_stop_ends_the_process():
    with ServerProcess([sys.executable, "-c", READY_SCRIPT], timeout_s=30) as server:
        assert server.ready["event"] == "ready" and server.ready["handler"] == "test"
        assert server.host == "127.0.0.1" and server.port > 0
        pid = server.pid
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()


def test_a_server_that_exits_early_reports_its_stderr():
    script = "import sys; print('bind: address in use', file=sys.stderr); sys.exit(3)"
    with pytest.raises(ServerStartError,
                       match=r"exited \(status 3\) before it was ready: bind: address in use"):
        ServerProcess([sys.executable, "-c", script], name="test server").start()


def test_a_silent_server_times_out_and_is_stopped():
    t0 = time.monotonic()
    with pytest.raises(ServerStartError, match=r"did not report ready within 1 s"):
        ServerProcess([sys.executable, "-c", "import time; time.sleep(60)"],
                      timeout_s=1, grace_s=2).start()
    assert time.monotonic() - t0 < 10


def test_pinfactory_serve_mistakes_reach_the_caller_as_one_line(tmp_path):
    with pytest.raises(ServerStartError, match="not a training run"):
        ServerProcess(serve_command("heads", tmp_path / "missing", "--port", "0")).start()


def test_pinfactory_serve_graph_units_answer_and_stop_on_sigterm_or_eof(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the config's unit entries live in the tests package
    config = tmp_path / "graph.toml"
    config.write_text(GRAPH)
    cmd = serve_command("graph", config, "--units", "r", "--port", "0")

    async def ask(port: int) -> list[list[int]]:
        async with await connect_tcp("127.0.0.1", port, device_id="g", key=None) as c:
            values = [list((await c.request(Data(1, i, Vector(np.array([i])))))
                           .value) for i in range(3)]
            with pytest.raises(RemoteError, match="MALFORMED: stream_id=0 names no served"):
                await c.request(Data(0, 9, Vector(np.zeros(1))), timeout=5)
            return values

    # a loaded machine may take more than the default 5 s to stop torch and the graph cleanly;
    # the wait ends as soon as the process exits
    server = ServerProcess(cmd, timeout_s=120, grace_s=60)
    with server:
        assert server.ready["handler"] == "graph" and server.ready["units"] == ["r"]
        assert asyncio.run(ask(server.port)) == [[0, 0], [0, 1], [0, 2]]  # act, obs mod 3
        code = server.stop()
    assert code == 0  # SIGTERM is a clean stop

    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready" and ready["port"] > 0
        proc.stdin.close()  # --until-eof: the parent went away
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_pinfactory_serve_takes_its_options_from_a_config_file(tmp_path, monkeypatch):
    """`serve --config FILE` alone starts the server the file describes; options given win."""
    monkeypatch.chdir(ROOT)
    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    config = tmp_path / "serve.toml"
    config.write_text(f'target = "{graph}"\nhandler = "graph"\nunits = "m"\nport = 7\n'
                      "until_eof = true\n")
    cmd = [sys.executable, "-m", "device.command_line", "serve", "--config", str(config),
           "--units", "r", "--port", "0"]
    with ServerProcess(cmd, timeout_s=120) as server:
        assert server.ready["handler"] == "graph"
        assert server.ready["units"] == ["r"]  # the option over the file's "m"
        assert server.port not in (0, 7)  # --port 0 over the file's 7: any free port
