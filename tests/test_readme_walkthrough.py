"""The README's "Using it" block, run as written, in order, with small budgets.

Each command runs in one empty folder, as on a fresh checkout (it reads only what the commands
before it wrote). The only changes are smaller budgets (``BUDGETS``) and a free port for the
server in place of 7600; the only lines not run are those in ``SKIPPED``, each with its
reason. Any other line the block gains must be taught
to this test, so the README cannot drift from what runs.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent

# (flag, README value) -> the value run here
BUDGETS = {
    ("--steps", "50000"): "256",
    ("--steps", "100000"): "1024",
    ("--eval-every", "10000"): "512",
    ("--checkpoint-every", "10000"): "512",
    ("--steps", "150000"): "256",
    ("--episodes", "50"): "2",
    ("--rt-episodes", "3"): "1",
    ("--episodes", "3"): "1",
    ("--decisions", "100"): "30",
}
# command prefix -> why it is not run here
SKIPPED = {
    "pinfactory firmware build": "needs root, mmdebstrap and a Debian mirror (bench/image_check)",
    "pinfactory firmware flash": "writes a real SD card",
    "pinfactory devices": "needs libusb and an attached edge device",
    "pinfactory device run --config /etc/pinfactory/device.toml": "runs on the device itself",
}
TIMEOUT_S = 300


def readme_commands(text: str) -> list[list[str]]:
    """The shell block under "## Using it" as argument lists, continuations joined and
    comments dropped."""
    section = text.split("## Using it", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block, "README's Using it section has no ```sh block"
    joined = block[1].replace("\\\n", " ")
    return [argv for line in joined.splitlines() if (argv := shlex.split(line, comments=True))]


def with_budgets(argv: list[str], port: int) -> list[str]:
    """``argv`` with the small budgets, and the server on ``port`` instead of 7600 (so that
    parallel runs on one machine do not collide)."""
    swaps = {**BUDGETS, ("--port", "7600"): str(port),
             ("--server", "127.0.0.1:7600"): f"127.0.0.1:{port}"}
    out = list(argv)
    for i in range(len(out) - 1):
        small = swaps.get((out[i], out[i + 1]))
        if small is not None:
            out[i + 1] = small
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def skipped(argv: list[str]) -> str | None:
    line = " ".join(argv)
    return next((why for prefix, why in SKIPPED.items() if line.startswith(prefix)), None)


def test_readme_commands_are_all_handled():
    """Every line is one the walkthrough runs or skips, and every command line parses (the
    skipped ones included)."""
    from device.command_line import build_parser

    commands = readme_commands((ROOT / "README.md").read_text())
    assert commands[0] == [".", ".venv/bin/activate"]
    parser = build_parser()
    for argv in commands[1:]:
        assert argv[0] in ("pinfactory", "kill"), f"the walkthrough cannot run {argv}"
        if argv[0] == "pinfactory":
            parser.parse_args([a for a in argv[1:] if a != "&"])
    for prefix in SKIPPED:  # every skip still names a README line
        assert any(" ".join(a).startswith(prefix) for a in commands), prefix


def test_readme_walkthrough_runs_as_written(tmp_path):
    commands = readme_commands((ROOT / "README.md").read_text())
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}",
               EGL_PLATFORM="surfaceless", OMP_NUM_THREADS="1")
    background: list[subprocess.Popen] = []
    outputs: dict[str, str] = {}
    port = free_port()
    try:
        for argv in commands:
            if argv[0] == ".":  # activation: the venv's bin is on PATH already
                continue
            if skipped(argv):
                continue
            if argv == ["kill", "%1"]:
                server = background.pop(0)
                server.terminate()
                assert server.wait(30) in (0, -15)
                continue
            argv = with_budgets(argv, port)
            if argv[-1] == "&":
                background.append(_start_in_background(argv[:-1], tmp_path, env))
                continue
            proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True,
                                  timeout=TIMEOUT_S)
            assert proc.returncode == 0, f"{shlex.join(argv)}\n{proc.stdout}\n{proc.stderr}"
            outputs[" ".join(argv[:3])] = proc.stdout
    finally:
        for proc in background:
            proc.kill()
            proc.wait()
    _check_results(tmp_path, outputs)


def _start_in_background(argv: list[str], cwd: Path, env: dict) -> subprocess.Popen:
    """Start a server and wait for its ready line, as a user waits before the next command."""
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    assert '"ready"' in line, f"{shlex.join(argv)} said {line!r}"
    return proc


def _check_results(d: Path, outputs: dict[str, str]) -> None:
    train = outputs["pinfactory train --algo"]
    assert "final return" in train and "random play ~" in train and "max 500" in train
    assert "resumed at step 512" in outputs["pinfactory train --resume"]
    record = json.loads((d / "runs/cp/train.json").read_text())
    assert record["complete"] and record["steps_done"] == 1024 and record["final_eval"]
    assert "± " in outputs["pinfactory eval runs/cp"] and "seeds 1000000..1000009" in \
        outputs["pinfactory eval runs/cp"]
    for path in ("runs/cp/model.zip", "runs/cp/encoder.json", "runs/cp/best/model.json",
                 "runs/cp/checkpoints/step_1024/train_state.json", "cp.gif",
                 "bundles/cp/manifest.json",
                 "keys.json", "device.key", "screenshot.png", "device.toml", "device-pi.toml",
                 "features/screenshot.npy", "metrics.jsonl", "runs/calf/eval_summary.json",
                 "graphs/graph.toml", "trace.jsonl", "timeline.png"):
        assert (d / path).exists(), path
    store = json.loads((d / "keys.json").read_text())
    assert store["devices"]["pi-01"] == (d / "device.key").read_text().strip()
    summary = json.loads(outputs["pinfactory device run"].strip().splitlines()[-1])
    assert summary["decisions"] == 30 and summary["disconnected"] == 0  # keys.json accepted it
    assert summary["timeouts"] < 15 and summary["latency_ms_p50"] is not None
    assert summary["bytes_per_decision"] == 484  # 4x11x11 uint8 features, not raw frames
    assert "sim-clean" in outputs["pinfactory calf eval"]
    assert "episode 0: return" in outputs["pinfactory graph run"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
