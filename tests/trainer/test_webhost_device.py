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
from trainer.hosts.webhost.device_config import device_config  # noqa: E402
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH  # noqa: E402
from trainer.lab.web_students.pointing_student import (  # noqa: E402
    SpatialSoftmaxHead,
    fold_inversion,
    save_student_run,
)
from trainer.library.miniconv import MiniConvEncoder  # noqa: E402
from trainer.library.serve.launcher import ServerProcess, serve_command  # noqa: E402

CLI = [sys.executable, "-m", "device.command_line"]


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


def test_folded_first_layer_is_exact_padding_included() -> None:
    """The raw-frame layer `folded` gives is the inverted-frame layer over 1 - x padded with
    ones, on every element (the map's padded last row and column too); over 1 - x padded with
    zeros it is not (those are the elements the old fold-then-fine-tune had to repair)."""
    import torch
    import torch.nn.functional as F

    from trainer.library.miniconv import store_rgba8

    torch.manual_seed(0)
    preset = get_preset("miniconv-4")  # its first layer alone: the map is the encoder's output
    spec = dataclasses.replace(preset, frame_stack=1, height=84, width=84,
                               layers=preset.layers[:1])
    encoder = MiniConvEncoder(spec)
    first = encoder.layers[0]
    rgb = first.input_channels
    w, b = first.conv.weight.detach().index_select(1, rgb).clone(), first.conv.bias.detach()
    x = torch.rand(4, 3, 84, 84)
    x[:, :, :, 60:] = 1.0  # white page at the right edge, as MiniWoB++'s

    def inverted(pad_value: float) -> torch.Tensor:
        padded = F.pad(1.0 - x, first.padding, value=pad_value)
        y = F.conv2d(padded, w, b, first.layer.stride)
        return store_rgba8(y, first.layer.scale, first.offset)

    with torch.no_grad():
        b = b.clone() + torch.rand_like(b) * 0.1
        first.conv.bias.copy_(b)
        fold_inversion(encoder)
        raw = encoder(x)
        ones, zeros = inverted(1.0), inverted(0.0)
    assert raw.shape == (4, 8, 42, 42)
    diff = (raw - ones).abs() * 255
    assert float(diff.max()) <= 1.0 and float((diff > 0).float().mean()) < 1e-3
    edge = (raw - zeros).abs() * 255
    assert float(edge[..., :41, :41].max()) <= 1.0  # away from the padding the same
    assert float(edge[..., 41].max()) > 1.0 or float(edge[..., 41, :].max()) > 1.0


def test_a_two_click_episode_is_one_device_run_per_click(tmp_path: Path) -> None:
    """`play_device` on a two-step page (click-collapsible-nodelay): one `device run` per
    decision until the page's episode ends, each click reaching the page before the next run
    starts, and every process gone afterwards."""
    from trainer.hosts.webhost.browser_env import BrowserEnv
    from trainer.hosts.webhost.device_config import play_device
    from trainer.hosts.webhost.web_host import WebHost

    spec = dataclasses.replace(get_preset("miniconv-4"), frame_stack=1, height=84, width=84)
    encoder = MiniConvEncoder(spec)
    fold_inversion(encoder)
    with WebHost("click-collapsible-nodelay") as host:
        pids = host.pids()
        env = BrowserEnv(host=host, obs_size=(84, 84), filter="area")
        try:
            run = save_student_run(encoder, SpatialSoftmaxHead(spec.output_shape), tmp_path / "r",
                                   preprocess=env.preprocess, origin=env.origin,
                                   screen=env.screen, task_size=(TASK_WIDTH, TASK_HEIGHT),
                                   task=host.task)
            bundle = tmp_path / "bundle"
            subprocess.run([*CLI, "export", str(run), "--profile", "llvmpipe", "--out",
                            str(bundle)], check=True, timeout=60, capture_output=True)
            with ServerProcess(serve_command("heads", run, "--port", "0"),
                               timeout_s=60) as server:
                cfg = tmp_path / "device.toml"
                cfg.write_text(device_config(host.ready(), bundle, server.port))
                won, latency, wall = play_device(env, cfg, seed=0, decisions=2)
            assert host.page is not None
            state = host.page.state()
        finally:
            env.close()
    assert 1 <= len(wall) <= 2 and (len(wall) == 2 or state["done"]), (wall, state)
    assert state["ups"] >= len(wall)  # each decision's click reached the page
    assert len(latency) == len(wall) and won == bool(state["done"] and state["reward"] > 0)
    assert not [pid for pid in pids if _alive(pid)]
