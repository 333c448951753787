"""`pinfactory device run` from a TOML config, against a real server on loopback."""

import json
import socket

import numpy as np
import pytest
from PIL import Image

from device.command_line import main
from device.config import load_device_config
from shaders.compiler import compile_encoder
from shaders.spec import get_preset
from shaders.weights import random_weights
from tests.device.run_support import ServerThread, emulated_device_toml


def test_device_run_from_config_sends_features_and_notifies_systemd(tmp_path, monkeypatch,
                                                                     capsys):
    spec = get_preset("miniconv-4")
    compile_encoder(spec, random_weights(spec, np.random.default_rng(0)),
                    "llvmpipe").write(tmp_path / "bundle")
    Image.new("RGB", (160, 120), (30, 60, 90)).save(tmp_path / "screen.png")
    notify_path = tmp_path / "notify.sock"
    sd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sd.bind(str(notify_path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(notify_path))
    server = ServerThread()
    try:
        (tmp_path / "device.toml").write_text(f"""
[gadget]
name = "read-by-the-firmware"
[server]
port = {server.port}
device_id = "pi-01"
[encoder]
bundle = "{tmp_path / 'bundle'}"
executor = "gl"
[capture]
type = "images"
paths = ["{tmp_path / 'screen.png'}"]
fps = 200
[control]
deadline_ms = 2000
[actuator]
type = "log"
""")
        assert main(["device", "run", "--config", str(tmp_path / "device.toml"),
                     "--decisions", "5"]) == 0
    finally:
        server.stop()
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["actions"] == 5 and summary["bytes_per_decision"] == 484
    assert server.shapes == [(4, 11, 11)] * 5
    messages = [sd.recv(64) for _ in range(6)]
    assert messages[0] == b"READY=1" and messages[1:] == [b"WATCHDOG=1"] * 5


@pytest.mark.parametrize("text, message", [
    ("[encoder]\nexecutor = 'cuda'",
     r"d\.toml: \[encoder\] executor = 'cuda': expected one of 'gl', 'numpy'"),
    ("[control]\ndeadline_ms = -5", r"deadline_ms = -5"),
    ("[server]\nprot = 1", r"\[server\] prot: unknown key; known: host, port, device_id"),
    ("[server", r"not valid TOML"),
])
def test_bad_device_configs_name_the_field(tmp_path, text, message):
    path = tmp_path / "d.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_device_config(path)


class _ModeSwitch:
    """A capture plug-in whose host switches from 32x24 to 64x48 after three frames."""

    def __init__(self, section):
        self.i = 0

    async def next_frame(self):
        from device.capture.source import CapturedFrame

        h, w = (24, 32) if self.i < 3 else (48, 64)
        self.i += 1
        return CapturedFrame(np.full((h, w, 4), self.i, np.uint8), self.i - 1, 0.0)

    def close(self):
        pass


def test_device_run_follows_a_capture_mode_change(tmp_path, monkeypatch, capsys):
    from device.capture import source as capture

    monkeypatch.setattr(capture, "SOURCES", {**capture.SOURCES,
                                             "x11": "tests.device.test_run_command:_ModeSwitch"})
    server = ServerThread()
    try:
        (tmp_path / "device.toml").write_text(f"""
[server]
port = {server.port}
[encoder]
mode = "server-only"
[capture]
type = "x11"
crop = [0, 0, 48, 40]
[actuator]
type = "log"
""")
        assert main(["device", "run", "--config", str(tmp_path / "device.toml"),
                     "--decisions", "6"]) == 0
    finally:
        server.stop()
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["mode_changes"] == 1
    # the window does not fit the first mode (whole frame), and is the crop again in the second
    assert server.shapes == [(24, 32, 4)] * 3 + [(40, 48, 4)] * 3


def test_device_run_writes_live_metrics_while_it_runs(tmp_path, capsys):
    server = ServerThread()
    metrics = tmp_path / "device.jsonl"
    config = emulated_device_toml(tmp_path, server.port, '[actuator]\ntype = "log"\n',
                                  mode="32x24@100")
    try:
        assert main(["device", "run", "--config", str(config), "--decisions", "40",
                     "--metrics", str(metrics), "--metrics-interval", "0.1",
                     "--thumbnail-every", "0.1"]) == 0
    finally:
        server.stop()
    records = [json.loads(line) for line in metrics.read_text().splitlines()]
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # 40 decisions at 100 Hz take ~0.4 s: several interval records, then the last one
    assert len(records) >= 3
    assert all(r["type"] == "device" and r["device_id"] == "device" for r in records)
    decisions = [r["decisions"] for r in records]
    assert decisions == sorted(decisions) and decisions[-1] == summary["decisions"] == 40
    assert records[0]["connected"] and records[0]["decisions_per_s"] > 0
    assert records[-1]["latency_ms_p95"] >= records[-1]["latency_ms_p50"] > 0
    assert records[-1]["sink"]["name"] == "log"
    # what it sees, beside the records: the latest frame (32x24 is under the 160 px width)
    assert records[-1]["thumbnail"] == "device.frame.png" and records[-1]["last_action"] == 1
    from PIL import Image

    with Image.open(tmp_path / "device.frame.png") as image:
        assert image.size == (32, 24)
    assert not list(tmp_path.glob("*.tmp"))


def test_device_run_refuses_a_zero_metrics_interval(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["device", "run", "--config", str(tmp_path / "d.toml"), "--metrics-interval", "0"])
    assert exit_info.value.code == 2
    assert "--metrics-interval" in capsys.readouterr().err
