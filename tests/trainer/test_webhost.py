"""The real host: Xvfb + Chromium running MiniWoB++ pages, played only through HID reports."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.trainer.webhost_support import require_browser_host

require_browser_host()

from gymnasium.utils.env_checker import check_env  # noqa: E402

from trainer.hosts.webhost.browser_env import BrowserEnv  # noqa: E402
from trainer.hosts.webhost.page import check_task  # noqa: E402
from trainer.hosts.webhost.scripted import ScriptedPolicy, play_episode  # noqa: E402
from trainer.hosts.webhost.web_host import WebHost  # noqa: E402
from trainer.hosts.webhost.xserver import XServer  # noqa: E402
from trainer.library.procs import alive  # noqa: E402


def test_a_scripted_episode_through_hid_gets_the_page_reward_and_stops_everything():
    with WebHost("click-test") as host:
        env = BrowserEnv(host=host, action="absolute")
        ret, steps, info = play_episode(env, ScriptedPolicy(env), seed=3)
        page_reward = host.page.state()["reward"]
        started = host.pids()
        x_pid = host.xserver.pid
        # every input the page saw came through the HID driver: one press, one release
        assert host.driver.delivered >= 3 and host.page.state()["ups"] == 1
        env.close()
    assert page_reward > 0 and ret == pytest.approx(page_reward) and steps == 1
    assert info["clicked"]["id"] == "subbtn" and info["url"].endswith("click-test.html")
    assert info["instruction"] == "Click the button." and info["navigated"] is False
    assert x_pid in started and len(started) >= 3
    assert not [p for p in started if alive(p)]


@pytest.fixture(scope="module")
def host():
    with WebHost("click-test", timeout_s=3.0) as h:
        yield h


def test_browser_env_passes_the_env_checker_in_both_action_kinds(host):
    # The checker steps twice from one seed and compares the rewards: MiniWoB++'s time-scaled
    # reward differs with the milliseconds each episode took, so it checks the raw reward.
    for kwargs in ({"observation": "fovea", "action": "nudge", "text": True},
                   {"observation": "task", "action": "absolute", "text": True}):
        env = BrowserEnv(host=host, reward="raw", **kwargs)
        check_env(env, skip_render_check=True)
        env.close()
    assert host.browser is not None  # the shared host survives its envs


def test_fovea_is_centred_on_the_cursor_and_padded_at_the_screen_edge(host):
    env = BrowserEnv(host=host, observation="fovea", action="nudge", max_steps=50)
    _, info = env.reset(seed=0)
    assert info["cursor_task"] == (80, 105)  # parked at the task area's centre
    for _ in range(15):  # push the cursor towards the top-left corner of the screen
        obs, *_, info = env.step(1)
    assert info["cursor"][1] == 161 - 150
    assert obs.shape == (96, 96, 3)
    rows = 48 - info["cursor"][1]
    assert not obs[:rows].any() and obs[rows:].any()  # zero padding above the screen
    env.close()


def test_scripted_teacher_solves_typing_and_nudging_tasks(host):
    env = BrowserEnv(host=host, action="nudge", text=True, max_steps=40)
    policy = ScriptedPolicy(env)
    host.task = "enter-text"
    host.page.url = host.url
    host.browser.call(host.page.open)
    try:
        ret, steps, info = play_episode(env, policy, seed=5)
        assert ret > 0 and steps > 3 and info["clicked"]["text"] == "Submit"
    finally:
        host.task = "click-test"
        host.page.url = host.url
        host.browser.call(host.page.open)
        env.close()


def test_the_scripted_policy_counts_the_steps_it_found_nothing_to_do(host):
    """What `webhost play` warns about: a task whose plan names an element the page lacks
    (click-dialog's button, asked of the click-test page) is played as no-ops, each counted."""
    env = BrowserEnv(host=host, action="absolute", max_steps=4)
    policy = ScriptedPolicy(env)
    try:
        host.task = "click-dialog"  # the plan; the page is still click-test's
        ret, steps, _ = play_episode(env, policy, seed=2)
        assert steps == 4 and policy.lost_steps == 4 and ret <= 0
        host.task = "click-test"
        ret, steps, _ = play_episode(env, policy, seed=2)
        assert ret > 0 and policy.lost_steps == 0
    finally:
        host.task = "click-test"
        env.close()


def test_a_page_that_stops_answering_is_restarted_cleanly(host):
    env = BrowserEnv(host=host, action="absolute")
    env.reset(seed=1)
    old = host.browser.pids
    host.browser.driver.execute_script("setTimeout(function () { while (true) {} }, 20);")
    time.sleep(0.2)  # the page is now stuck in its loop
    obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
    assert info["restarted"] and truncated and not terminated and reward == 0.0
    assert "did not answer within 3 s" in info["error"]
    assert not [p for p in old if alive(p)]  # the stale browser is gone, all of it
    ret, _, _ = play_episode(env, ScriptedPolicy(env), seed=2)
    assert ret > 0 and env.restarts == 1
    env.close()


def test_unknown_task_names_near_ones():
    with pytest.raises(ValueError, match=r"task = 'click-buton'.*near names: click-button"):
        check_task("click-buton")


def test_no_x_server_is_one_clear_line():
    with pytest.raises(RuntimeError, match=r"no X server on display :87"):
        WebHost("click-test", display=":87", start_x=False).start()


def test_missing_chromium_or_xvfb_leaves_nothing_behind(tmp_path):
    h = WebHost("click-test", chromium=str(tmp_path / "chromium"))
    with pytest.raises(RuntimeError, match=r"chromium not found: install Debian's chromium"):
        h.start()
    assert h.xserver is None and h.browser is None
    with pytest.raises(RuntimeError, match=r"Xvfb-none not found on PATH: install the xvfb"):
        XServer(binary="Xvfb-none").start()
    with pytest.raises(ValueError, match=r"mode = '1280x70000': height 70000 out of range"):
        XServer("1280x70000")


def test_hosts_run_side_by_side_on_their_own_displays():
    with XServer("320x240") as a, XServer("320x240") as b:
        assert a.display != b.display and a.running and b.running
        pids = (a.pid, b.pid)
    assert not any(alive(p) for p in pids)


CLI = [sys.executable, "-m", "device.command_line"]


def test_webhost_run_prints_a_ready_line_and_stops_everything():
    proc = subprocess.Popen([*CLI, "webhost", "run", "--task", "click-button", "--mode",
                             "1024x600", "--seconds", "1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready" and ready["mode"] == "1024x600x24"
        assert ready["url"].startswith("http://127.0.0.1:") and "click-button" in ready["url"]
        assert set(ready["hid"]) == {"keyboard", "abs-mouse", "rel-mouse"}
        assert all(Path(p).exists() for p in ready["hid"].values())
        assert ready["display"].startswith(":") and ready["content_origin"][0] == 0
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert json.loads(out)["event"] == "stopped"
    assert not [p for p in ready["pids"] if alive(p)]
    assert not any(Path(p).exists() for p in ready["hid"].values())


def test_webhost_run_refuses_an_unknown_task_in_one_line():
    proc = subprocess.run([*CLI, "webhost", "run", "--task", "click-tset"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "pinfactory webhost run: error: task = 'click-tset': MiniWoB++ has no such task "
        "(130 tasks; near names: click-test, click-test-2, click-shape, click-tab)"]


def test_an_unknown_reward_kind_is_refused_before_anything_starts():
    with pytest.raises(ValueError, match=r"reward = 'fast': must be one of time, raw"):
        BrowserEnv("click-test", reward="fast")
