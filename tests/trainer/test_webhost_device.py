"""A pointing student plays a real host through the device: `pinfactory webhost run` (the host),
`pinfactory serve` (the head) and `pinfactory device run` (x11 capture of the host's display,
the GL encoder from the exported bundle, HID reports to the host's absolute-mouse node)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("selenium")
pytest.importorskip("Xlib")
if not (shutil.which("Xvfb") and Path("/usr/bin/chromium").exists()
        and Path("/usr/bin/chromedriver").exists()):
    pytest.skip("needs Xvfb, chromium and chromium-driver", allow_module_level=True)

from shaders.preprocess import CropWindow, Preprocess  # noqa: E402
from shaders.spec import get_preset  # noqa: E402
from trainer.miniconv import MiniConvEncoder  # noqa: E402
from trainer.serve.launcher import ServerProcess, serve_command  # noqa: E402
from trainer.webhost.deploy import device_config  # noqa: E402
from trainer.webhost.page import TASK_HEIGHT, TASK_WIDTH  # noqa: E402
from trainer.webhost.student import (  # noqa: E402
    SpatialSoftmaxHead,
    fold_inversion,
    save_student_run,
)

CLI = [sys.executable, "-m", "trainer.cli"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _pointer(display: str) -> tuple[int, int]:
    from Xlib.display import Display

    d = Display(display)
    try:
        p = d.screen().root.query_pointer()
        return p.root_x, p.root_y
    finally:
        d.close()


def test_untrained_student_moves_the_hosts_pointer_through_the_device(tmp_path: Path) -> None:
    host = subprocess.Popen([*CLI, "webhost", "run", "--task", "click-test", "--episode"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    pids: list[int] = []
    try:
        ready = json.loads(host.stdout.readline())
        assert ready["event"] == "ready", ready
        pids = ready["pids"]
        screen = tuple(int(v) for v in ready["mode"].split("x")[:2])
        origin = tuple(ready["content_origin"])
        spec = dataclasses.replace(get_preset("miniconv-4"), frame_stack=1, height=84,
                                   width=84)
        encoder = MiniConvEncoder(spec)
        fold_inversion(encoder)
        preprocess = Preprocess("area", CropWindow(*origin, TASK_WIDTH, TASK_HEIGHT),
                                (screen[1], screen[0]))
        run = save_student_run(encoder, SpatialSoftmaxHead(spec.output_shape), tmp_path / "run",
                               preprocess=preprocess, origin=origin, screen=screen,
                               task_size=(TASK_WIDTH, TASK_HEIGHT), task="click-test")
        bundle = tmp_path / "bundle"
        subprocess.run([*CLI, "export", str(run), "--profile", "llvmpipe", "--out",
                        str(bundle)], check=True, timeout=60, capture_output=True)
        before = _pointer(ready["display"])
        with ServerProcess(serve_command("heads", run, "--port", "0"), timeout_s=60) as server:
            cfg = tmp_path / "device.toml"
            cfg.write_text(device_config(ready, bundle, server.port, decisions=3))
            done = subprocess.run([*CLI, "device", "run", "--config", str(cfg)],
                                  capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr[-2000:]
        summary = json.loads(done.stdout.strip().splitlines()[-1])
        assert summary["decisions"] == 3 and summary["timeouts"] == 0, summary
        assert sum(summary["sink"].values()) >= 3, summary
        # the pointer left the screen's centre for the task area, where the head points
        after = _pointer(ready["display"])
        assert after != before
        ox, oy = origin
        assert ox <= after[0] < ox + TASK_WIDTH and oy <= after[1] < oy + TASK_HEIGHT, after
    finally:
        if host.poll() is None:
            host.send_signal(signal.SIGTERM)
        try:
            out, _ = host.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(host.pid, signal.SIGKILL)
            out, _ = host.communicate()
    assert '"stopped"' in out
    assert not [pid for pid in pids if _alive(pid)]
