"""`pinfactory device run` stops on what no retry mends and keeps retrying what may heal
(docs: `pinfactory device run --help`, "exit status"): a wrong key or an unknown device id is
one line and exit 2 at once, after one handshake, and so is a refusal of the first DATA; an
unreachable server is retried while a bounded run goes on, and a run that got no ACTION at all
exits 3, saying why."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import threading
import time

import pytest

from bridge import ErrorCode, KeyStore, serve_tcp
from device.command_line import main
from tests.device.run_support import emulated_device_toml

KEY = bytes(range(32))


class KeyedServer:
    """A bridge server holding the key of ``pi-01``, on an event loop thread of its own,
    answering each DATA with ``handler`` (default: action 1)."""

    def __init__(self, handler=lambda session, data: 1) -> None:
        self.loop = asyncio.new_event_loop()
        started = threading.Event()

        async def start():
            self.server = await serve_tcp("127.0.0.1", 0, handler,
                                          keys=KeyStore({"pi-01": KEY}))
            started.set()

        self.thread = threading.Thread(target=lambda: (self.loop.run_until_complete(start()),
                                                       self.loop.run_forever()), daemon=True)
        self.thread.start()
        started.wait(10)
        self.port = self.server.port

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture
def keyed():
    server = KeyedServer()
    yield server
    server.stop()


def device_config(tmp_path, port: int, device_id: str, key: bytes):
    key_file = tmp_path / "device.key"
    key_file.write_text(key.hex() + "\n")
    key_file.chmod(0o600)
    config = emulated_device_toml(tmp_path, port, '[actuator]\ntype = "log"\n')
    config.write_text(config.read_text().replace(
        "[server]\n", f'[server]\ndevice_id = "{device_id}"\nkey_file = "{key_file}"\n', 1))
    return config


@pytest.mark.parametrize("device_id, key", [("pi-01", bytes(32)), ("pi-99", KEY)],
                         ids=["wrong key", "unknown device id"])
def test_a_refused_handshake_is_one_line_and_exit_2_without_retries(tmp_path, keyed, capsys,
                                                                     caplog, device_id, key):
    caplog.set_level(logging.INFO, logger="bridge.session")
    config = device_config(tmp_path, keyed.port, device_id, key)
    t0 = time.monotonic()
    status = main(["device", "run", "--config", str(config), "--decisions", "50"])
    elapsed = time.monotonic() - t0
    out, err = capsys.readouterr()
    assert status == 2 and elapsed < 4.0  # at once: not the 5 s a first connection may take
    (line,) = err.strip().splitlines()
    assert line.startswith("pinfactory device run: error: the policy server refused this "
                           f"device (AUTH_FAILED): authentication failed for device "
                           f"'{device_id}'; [server] device_id and key_file must match")
    tries = [r for r in caplog.records if "AUTH_FAILED" in r.getMessage()]
    assert len(tries) == 1, [r.getMessage() for r in tries]  # one handshake, no retries
    assert out == ""  # no decision was made, no summary


def test_a_refused_first_data_is_one_line_and_exit_2(tmp_path, capsys):
    def refuse(session, data):  # as `pinfactory serve` answers a feature map of another shape
        session.fail(ErrorCode.BUNDLE_REFUSED, "bundle refused: feature map shape (16, 11, 11) "
                     "does not match the policy's (4, 11, 11)")

    server = KeyedServer(refuse)
    try:
        config = device_config(tmp_path, server.port, "pi-01", KEY)
        status = main(["device", "run", "--config", str(config), "--decisions", "50"])
    finally:
        server.stop()
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    (line,) = err.strip().splitlines()
    assert line == ("pinfactory device run: error: the policy server refused this device "
                    "(BUNDLE_REFUSED): bundle refused: feature map shape (16, 11, 11) does not "
                    "match the policy's (4, 11, 11); [encoder] bundle must be exported from the "
                    "run the server serves (`pinfactory export RUN`)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_server_is_retried_and_a_bounded_run_without_actions_exits_3(
        tmp_path, capsys, caplog):
    caplog.set_level(logging.DEBUG, logger="device.runtime")
    config = emulated_device_toml(tmp_path, free_port(), '[actuator]\ntype = "log"\n')
    assert main(["device", "run", "--config", str(config), "--decisions", "3"]) == 3
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["decisions"] == 3 and summary["actions"] == 0
    assert summary["disconnected"] == 3
    (line,) = err.strip().splitlines()
    assert line.startswith("pinfactory device run: error: no decision from the policy "
                           "server: all 3 decisions used the fallback (hold); last: policy "
                           "server unreachable (")
    assert "Connect call failed" in line
    tries = [r for r in caplog.records if "unreachable" in r.getMessage()]
    assert len(tries) >= 3  # retried with backoff all the while (the repeats at DEBUG)
