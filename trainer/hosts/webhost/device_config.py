"""The device's config for playing a host (`pinfactory webhost run`) through capture and HID.

`device_config` turns the host's ready record (display, gadget nodes, the page's origin) and a
policy server's address into a ``device.toml`` for `pinfactory device run`: ``[capture] type =
"x11"`` on the host's display, cropped to MiniWoB++'s task area, and the HID sink writing the
absolute mouse's reports (``mapping = "absolute"``, ``button = "click"``) to the host's node.
`play_device` plays one episode of a :class:`BrowserEnv`'s page with such a config: one
`device run --decisions 1` per decision until the page's episode is done.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from trainer.hosts.webhost.browser_env import FRAME_JS, BrowserEnv

CLI = [sys.executable, "-m", "device.command_line"]


def device_config(ready: Mapping[str, Any], bundle: str | Path, port: int, *,
                  host: str = "127.0.0.1", executor: str = "gl", decisions: int = 0,
                  deadline_ms: float = 2000.0, fps: float = 60.0,
                  encoder_mode: str = "split") -> str:
    """A ``device.toml`` (text) that plays the host of ``ready`` (a web or files host's
    ready record) with the policy at ``host:port`` and the encoder ``bundle``
    (``encoder_mode="server-only"``: no encoder, the device sends its frames)."""
    if encoder_mode not in ("split", "server-only"):
        raise ValueError(f"encoder_mode = {encoder_mode!r}: must be split or server-only")
    def v(value: object) -> str:
        return json.dumps(value)  # JSON strings, numbers and lists are TOML values

    return "\n".join([
        "[server]", f"host = {v(host)}", f"port = {int(port)}", "",
        "[encoder]", f"bundle = {v(str(bundle))}", f"executor = {v(executor)}",
        f"mode = {v(encoder_mode)}", "",
        "[capture]", 'type = "x11"', f"display = {v(ready['display'])}", f"fps = {v(fps)}",
        "",
        "[control]", f"deadline_ms = {v(deadline_ms)}", f"decisions = {int(decisions)}", "",
        "[actuator]", 'type = "hid"', 'mapping = "absolute"', 'button = "click"',
        f"node = {v(ready['hid']['abs-mouse'])}", ""])


def device_run(cfg: Path, decisions: int, metrics: Path | None = None) -> dict[str, Any]:
    """`pinfactory device run` for ``decisions``; its final JSON summary."""
    extra = ["--metrics", str(metrics)] if metrics else []
    done = subprocess.run([*CLI, "device", "run", "--config", str(cfg), "--decisions",
                           str(decisions), *extra], capture_output=True, text=True,
                          timeout=120)
    if done.returncode != 0:
        raise RuntimeError(f"device run failed ({done.returncode}): {done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def wait_click(env: BrowserEnv, ups: int, timeout_s: float = 3.0) -> dict[str, Any]:
    """The page's state once it has seen more than ``ups`` mouse-ups or its episode is done
    (or ``timeout_s`` passed), after it painted the frame the click made."""
    browser, page = env.host.browser, env.host.page
    assert browser is not None and page is not None
    deadline = time.monotonic() + timeout_s
    state = page.state()
    while (not state.get("done") and state.get("ups", 0) <= ups
           and time.monotonic() < deadline):
        time.sleep(0.02)
        state = page.state()
    browser.call(browser.driver.execute_async_script, FRAME_JS)
    return state


def play_device(env: BrowserEnv, cfg: Path, seed: int, decisions: int
                ) -> tuple[bool, list[float], list[float]]:
    """One episode through the device: the page seeded as BrowserEnv seeds it, then one
    `device run --decisions 1` per decision until the page's episode is done (at most
    ``decisions``); (won, the runs' decision latencies, their wall-clock seconds)."""
    assert env.host.page is not None
    env.reset(seed=seed)
    latency, wall = [], []
    state: dict[str, Any] = {}
    for _ in range(decisions):
        ups = env.host.page.state().get("ups", 0)
        t0 = time.perf_counter()
        summary = device_run(cfg, 1)
        wall.append(time.perf_counter() - t0)
        if summary.get("latency_ms_p50") is not None:
            latency.append(summary["latency_ms_p50"])
        state = wait_click(env, ups)
        if state.get("done"):
            break
    return bool(state.get("done") and (state.get("reward") or 0) > 0), latency, wall
