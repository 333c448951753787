"""BrowserEnv's frames are never stale: a step's observation shows the page's response to
the click, and reset's first observation shows the hover state of the parked pointer."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.trainer.webhost_support import require_browser_host

require_browser_host()

from trainer.hosts.webhost.browser_env import BrowserEnv, grab_region  # noqa: E402
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH  # noqa: E402

# at every mouse move, the frame mark's colour then (the frame the page had last marked)
RECORD_MOVES_JS = """
window.__pfMoves = [];
window.addEventListener('mousemove', function (e) {
  var m = document.getElementById('__pf_mark');
  window.__pfMoves.push([e.clientX, e.clientY, m ? m.style.background : null]);
}, true);
"""
CLICK_CANVAS_LEFT = 165  # MiniWoB++ draws each click as a blue dot on a canvas right of #wrap


def task_action(x: float, y: float, click: bool) -> np.ndarray:
    return np.array([x / (TASK_WIDTH - 1) * 2 - 1, y / (TASK_HEIGHT - 1) * 2 - 1,
                     1.0 if click else -1.0], np.float32)


@pytest.fixture(scope="module")
def env():
    e = BrowserEnv("click-dialog", action="absolute", max_steps=50)
    try:
        yield e
    finally:
        e.close()


def test_reset_grabs_after_the_parked_pointer_reached_the_page(env):
    """click-dialog seed 10041 parks the pointer on the dialog's close button: the first
    observation is taken once the park's move reached the page and a frame with its hover
    state is on the screen, so it matches what the screen shows a moment later."""
    driver = env.host.browser.driver
    for _ in range(3):
        env.reset(seed=1)
        env.step(task_action(5, 205, click=False))  # the pointer leaves the task's middle
        driver.execute_script(RECORD_MOVES_JS)
        obs, _ = env.reset(seed=10041)
        moves = driver.execute_script("return window.__pfMoves;")
        time.sleep(0.15)  # (a native tooltip would only come after about half a second)
        later = env._grab()
        ox, oy = env.origin
        cx, cy = env.cursor()
        park = [cx - ox, cy - oy]
        button = driver.execute_script(
            "var e = document.elementFromPoint(arguments[0], arguments[1]);"
            " return [e.className, e.matches(':hover')];", *park)
        assert "ui-dialog-titlebar-close" in button[0] and button[1]
        # the park's move (Chromium may repeat it after the page changes under the pointer)
        assert moves and all(m[:2] == park for m in moves), moves
        # the move came before the frame reset waited for was marked
        assert moves[0][2] != "rgb({}, {}, {})".format(*env.host.page.mark_rgb())
        assert env.mark_timeouts == 0
        assert np.array_equal(obs, later), int((obs != later).any(-1).sum())


def test_a_click_step_returns_once_the_clicks_frame_is_on_the_screen(env):
    """Right after a click step returns, the screen already shows what the click drew (the
    page's click dot), and the observation is the screen as it then stays."""
    env.reset(seed=3)
    ox, oy = env.origin
    for x, y in ((20, 200), (60, 195), (140, 205)):
        obs, *_ = env.step(task_action(x, y, click=True))
        dot = grab_region(env._sct, ox + CLICK_CANVAS_LEFT + x, oy + y, 1, 1)[0, 0]
        assert dot[2] > dot[0] + 60, dot  # blue already: the click's frame is on the screen
        time.sleep(0.1)
        assert np.array_equal(obs, env._grab())
    assert env.mark_timeouts == 0
