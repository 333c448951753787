"""BrowserEnv: a MiniWoB++ task on the real host, seen through the screen, played through HID.

Observations are the captured X screen through the device's own preprocess
(:func:`shaders.preprocess.preprocess_frame`): ``"task"`` is MiniWoB++'s 160x210 task area
(resized to ``obs_size`` if given), ``"fovea"`` a 96x96 window centred on the host's cursor,
zero-padded where it runs over the screen's edges (the thesis's foveated crop).

Actions, every one turned into HID reports by the device's builders and written to the
gadget's nodes, which the host's HID driver delivers to X (the deployment path):

- ``"absolute"``: Box(-1, 1, (3,)) = x, y over the task area and a click flag (> 0 clicks),
  through :class:`device.hid.mapping.AbsolutePointerMapping` (the whole screen's 0..32767);
  with ``text`` a 4th value picks what to type: the interval split into ``1 + V`` equal
  parts, the first types nothing, part ``k`` types ``vocabulary[k - 1]``.
- ``"nudge"``: Discrete(6 + V): :class:`device.hid.mapping.RelativeNudgeMapping`'s none, up,
  down, left, right, click, then one action per vocabulary entry.

Each reset parks the pointer at the task area's centre (one absolute report).

The vocabulary (V = 1 + ``token_slots`` with ``text``, else 0) is ``<Enter>`` and then the
words of the current instruction, punctuation and quotes stripped, first ``token_slots``
of them (slots past the end type nothing).

``info`` holds the instruction, the URL, ``navigated`` (the page loaded another document
during the step), ``clicked`` (the element under the last press: tag, id, text, bbox in task
pixels, or None), the cursor (screen and task pixels), MiniWoB's raw reward and reason, and
``restarted`` when the browser stopped answering and was restarted (the episode then ends,
truncated). The reward, when the task ends, is MiniWoB++'s own (``reward="time"``: scaled
down with the wall-clock time the episode took, in -1..1, as MiniWoB++'s environment gives it)
or the one without the time penalty (``reward="raw"``: -1 or 1, the same for the same seed and
actions however fast the machine is). With ``blur`` each reset also takes the keyboard focus
off the element that kept it from the last episode (MiniWoB++ reuses the page).
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from device.hid.mapping import AbsolutePointerMapping, RelativeNudgeMapping
from shaders.preprocess import CropWindow, Preprocess, check_filter, preprocess_frame
from trainer.hosts.webhost.chromium import BrowserTimeout
from trainer.hosts.webhost.gadget_io import GadgetWriters, grab_region, open_screen
from trainer.hosts.webhost.keyboard_text import text_reports
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH, wait_mark
from trainer.hosts.webhost.web_host import WebHost

OBSERVATIONS = ("task", "fovea")
ACTIONS = ("absolute", "nudge")
REWARDS = ("time", "raw")
FOVEA = 96
FIXED_VOCAB = ("<Enter>",)
SETTLE_TIMEOUT_S = 1.0
# resolves after the page has painted a frame (two animation frames)
BLUR_JS = "if (document.activeElement) { document.activeElement.blur(); }"
FRAME_JS = ("var done = arguments[arguments.length - 1];"
            "requestAnimationFrame(function () { requestAnimationFrame(function () {"
            " done(true); }); });")


def instruction_tokens(utterance: str, slots: int) -> list[str]:
    """The first ``slots`` distinct words of an instruction, quotes and punctuation stripped."""
    out: list[str] = []
    for word in utterance.split():
        w = word.strip("\"'.,!?:;()")
        if w and w not in out:
            out.append(w)
    return out[:slots]


class BrowserEnv(gym.Env):
    """A MiniWoB++ ``task`` (default click-test) on a :class:`WebHost`, started here unless
    ``host`` is given (then the task is the host's)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str | None = None, *, observation: str = "task",
                 action: str = "absolute", text: bool = False, token_slots: int = 8,
                 obs_size: tuple[int, int] | None = None, filter: str = "nearest",
                 nudge_step: int = 10, max_steps: int = 20, host: WebHost | None = None,
                 display: str | None = None, mode: str = "1280x720x24",
                 render_mode: str | None = None, reward: str = "time",
                 blur: bool = False) -> None:
        if reward not in REWARDS:
            raise ValueError(f"reward = {reward!r}: must be one of {', '.join(REWARDS)}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation = {observation!r}: must be one of "
                             f"{', '.join(OBSERVATIONS)}")
        if action not in ACTIONS:
            raise ValueError(f"action = {action!r}: must be one of {', '.join(ACTIONS)}")
        if not 1 <= max_steps <= 10_000:
            raise ValueError(f"max_steps = {max_steps}: out of range 1..10000")
        if not 0 <= token_slots <= 32:
            raise ValueError(f"token_slots = {token_slots}: out of range 0..32")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}: must be None or 'rgb_array'")
        self.filter = check_filter(filter)
        self.reward_key = "reward" if reward == "time" else "raw_reward"
        self.observation_kind, self.action_kind = observation, action
        self.text, self.token_slots = text, token_slots
        self.max_steps, self.render_mode = max_steps, render_mode
        self.blur = blur
        self.nudge = RelativeNudgeMapping(step=nudge_step)
        self.pointer = AbsolutePointerMapping(button="click")
        self.vocab_size = (len(FIXED_VOCAB) + token_slots) if text else 0
        if observation == "fovea":
            self.obs_size = obs_size or (FOVEA, FOVEA)
        else:
            self.obs_size = obs_size or (TASK_HEIGHT, TASK_WIDTH)
        self.observation_space = spaces.Box(0, 255, (*self.obs_size, 3), np.uint8)
        if action == "absolute":
            self.action_space = spaces.Box(-1.0, 1.0, (4 if text else 3,), np.float32)
        else:
            self.action_space = spaces.Discrete(self.nudge.n + self.vocab_size)
        if host is not None and task is not None and task != host.task:
            raise ValueError(f"task = {task!r}: the given host shows {host.task!r}")
        self._own_host = host is None
        self.host = host if host is not None else WebHost(task or "click-test", mode=mode,
                                                          display=display)
        self._io: GadgetWriters | None = None
        self._sct: Any = None
        self._state: dict[str, Any] = {}
        self._steps = 0
        self._frame: np.ndarray | None = None
        self.restarts = 0
        self.mark_timeouts = 0  # steps whose painted frame did not show within the timeout
        try:
            if self._own_host:
                self.host.start()
            self._attach()
        except BaseException:
            self.close()
            raise

    # -- the host's parts --------------------------------------------------------------

    def _attach(self) -> None:
        drv = self.host.driver
        assert drv is not None
        self.screen = (self.host.mode.width, self.host.mode.height)
        self._io = GadgetWriters(drv, self.screen)
        self._sct = open_screen(self.host.display)

    @property
    def _sent(self) -> int:
        """Reports written so far, counted as the driver counts deliveries."""
        return self._io.sent if self._io is not None else 0

    @property
    def origin(self) -> tuple[int, int]:
        """Screen position of the task area's top-left pixel."""
        assert self.host.browser is not None
        return self.host.browser.content_origin

    @property
    def preprocess(self) -> Preprocess:
        """The task area as a device crop of the whole screen (for ``device run``)."""
        ox, oy = self.origin
        w, h = self.screen
        return Preprocess(self.filter, CropWindow(ox, oy, TASK_WIDTH, TASK_HEIGHT), (h, w))

    @property
    def last_capture(self) -> np.ndarray | None:
        """The screen region the last observation was made from, as captured (before the
        preprocess's resize): the task area, or the fovea's part inside the screen."""
        return self._frame

    def cursor(self) -> tuple[int, int]:
        """The host's cursor in screen pixels (as the host's HID driver placed it)."""
        assert self.host.driver is not None
        return self.host.driver.host.x, self.host.driver.host.y

    def vocabulary(self) -> list[str]:
        """What the typing actions type now (empty strings for unused slots)."""
        if not self.text:
            return []
        tokens = instruction_tokens(self._state.get("utterance") or "", self.token_slots)
        return [*FIXED_VOCAB, *tokens, *[""] * (self.token_slots - len(tokens))]

    def elements(self, selector: str) -> list[dict[str, Any]]:
        """Visible page elements matching ``selector`` with bboxes in task-area pixels (for
        a DOM-reading teacher; the policy acting in this env never needs them)."""
        assert self.host.browser is not None and self.host.page is not None
        return self.host.browser.call(self.host.page.elements, selector)

    # -- observations --------------------------------------------------------------------

    def _grab(self) -> np.ndarray:
        ox, oy = self.origin
        if self.observation_kind == "task":
            frame = grab_region(self._sct, ox, oy, TASK_WIDTH, TASK_HEIGHT)
            self._frame = frame
            h, w = self.obs_size
            return preprocess_frame(frame, h, w, None, self.filter)[..., :3]
        cx, cy = self.cursor()
        h, w = self.obs_size
        sw, sh = self.screen
        x0, y0 = cx - w // 2, cy - h // 2
        gx0, gy0 = max(x0, 0), max(y0, 0)
        gx1, gy1 = min(x0 + w, sw), min(y0 + h, sh)
        out = np.zeros((h, w, 3), np.uint8)
        region = grab_region(self._sct, gx0, gy0, gx1 - gx0, gy1 - gy0)
        self._frame = region
        part = preprocess_frame(region, gy1 - gy0, gx1 - gx0, None, self.filter)
        out[gy0 - y0:gy1 - y0, gx0 - x0:gx1 - x0] = part[..., :3]
        return out

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        ox, oy = self.origin
        return grab_region(self._sct, ox, oy, TASK_WIDTH, TASK_HEIGHT)[..., :3]

    # -- actions ------------------------------------------------------------------------

    def _type_slot(self, slot: int) -> list[Any]:
        if slot < 0:
            return []
        word = self.vocabulary()[slot]
        return text_reports(word) if word else []

    def reports(self, action: Any) -> list[Any]:
        """The HID reports ``action`` becomes, in order (ValueError for a bad action)."""
        if self.action_kind == "nudge":
            a = int(np.asarray(action).reshape(()))
            if not 0 <= a < self.action_space.n:
                raise ValueError(f"action = {a}: out of range 0..{self.action_space.n - 1}")
            if a < self.nudge.n:
                return list(self.nudge(np.int64(a)))
            return self._type_slot(a - self.nudge.n)
        arr = np.asarray(action, dtype=np.float64).reshape(-1)
        if arr.shape != self.action_space.shape:
            raise ValueError(f"action has shape {arr.shape}, expected {self.action_space.shape}")
        if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
            raise ValueError(f"action = {arr.tolist()}: each value must be in -1..1")
        ox, oy = self.origin
        sw, sh = self.screen
        px = ox + (arr[0] + 1) / 2 * (TASK_WIDTH - 1)
        py = oy + (arr[1] + 1) / 2 * (TASK_HEIGHT - 1)
        sx = float(np.clip(px / (sw - 1) * 2 - 1, -1, 1))
        sy = float(np.clip(py / (sh - 1) * 2 - 1, -1, 1))
        out = list(self.pointer(np.array([sx, sy, arr[2]])))
        if self.text:
            slot = min(int((arr[3] + 1) / 2 * (self.vocab_size + 1)), self.vocab_size) - 1
            out += self._type_slot(slot)
        return out

    def _send(self, reports: list[Any]) -> tuple[int, int]:
        """Write reports to the gadget nodes; (mouse-ups, key-ups) the page should see."""
        assert self._io is not None
        return self._io.send(reports)

    # -- the page ------------------------------------------------------------------------

    def _settle(self, ups: int, keyups: int) -> tuple[dict[str, Any], bool]:
        """Wait until the page saw the input just sent (or navigated); (state, navigated).

        One round trip: the page itself waits for the mouse-up and key-up events the reports
        make and, when there were any, then colours its frame mark (the next frame holds the
        colour and the page's response); the screen is then polled until that frame is on
        it (:meth:`_wait_painted`)."""
        browser, page = self.host.browser, self.host.page
        assert browser is not None and page is not None and self.host.driver is not None
        if not (ups or keyups):  # else the page itself waits for them
            self.host.driver.wait_delivered(self._sent)
        want_ups = self._state.get("ups", 0) + ups
        want_keys = self._state.get("keyups", 0) + keyups
        try:
            state = browser.call(page.settle, want_ups, want_keys, bool(ups or keyups),
                                 SETTLE_TIMEOUT_S, None, True)
        except BrowserTimeout:
            state = browser.call(page.state)  # a navigation cut the wait short; else stale
        if state.get("token") != page.token:
            browser.call(page.instrument)
            return browser.call(page.state), True
        if ups or keyups:
            self.host.driver.wait_delivered(self._sent)
            self._wait_painted()
        return state, False

    def _wait_painted(self) -> None:
        """Wait until the frame the last marked settle coloured is on the X screen (the page's
        frame mark shows its colour; :data:`SETTLE_TIMEOUT_S` at most)."""
        page = self.host.page
        assert page is not None
        if page.mark_point is None or not page.mark:
            return
        ox, oy = self.origin
        mx, my = page.mark_point
        if not wait_mark(self._sct, ox + mx, oy + my, page.mark_rgb(), SETTLE_TIMEOUT_S):
            self.mark_timeouts += 1

    def _info(self, state: dict[str, Any], navigated: bool, clicked: Any) -> dict[str, Any]:
        ox, oy = self.origin
        cx, cy = self.cursor()
        if clicked is not None:
            left, top, w, h = clicked["bbox"]
            clicked = {"tag": clicked["tag"], "id": clicked["id"], "text": clicked["text"],
                       "bbox": [left, top, w, h]}
        return {"instruction": state.get("utterance"), "url": state.get("url"),
                "navigated": navigated, "clicked": clicked, "cursor": (cx, cy),
                "cursor_task": (cx - ox, cy - oy), "raw_reward": state.get("raw_reward"),
                "reason": state.get("reason"), "restarted": False, "task": self.host.task}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        for attempt in range(2):
            try:
                return self._reset(episode_seed)
            except BrowserTimeout:
                if attempt:
                    raise
                self._restart()
        raise AssertionError("unreachable")

    def _reset(self, episode_seed: int) -> tuple[np.ndarray, dict[str, Any]]:
        browser, page = self.host.browser, self.host.page
        assert browser is not None and page is not None
        self._steps = 0
        self._state = browser.call(page.start_episode, episode_seed)
        if self.blur:  # no element keeps the keyboard focus (and its ring) from the last episode
            browser.call(browser.driver.execute_script, BLUR_JS)
        moved = self._park()
        if self._state.get("token") != page.token:
            browser.call(page.instrument)
            self._state = browser.call(page.state)
        # the park's move reached the page (its hover styles apply), then one painted frame
        ox, oy = self.origin
        cx, cy = self.cursor()
        at = (cx - ox, cy - oy, moved)
        state = browser.call(page.settle, 0, 0, True, SETTLE_TIMEOUT_S, at, True)
        if state.get("token") == page.token:
            self._wait_painted()
        obs = self._stable_grab()
        return obs, self._info(self._state, False, None)

    def _park(self) -> bool:
        """Put the pointer at the task area's centre with one absolute report (as a device
        parks its pointer), so every episode starts from the same place; whether it moved."""
        before = self.cursor()
        ox, oy = self.origin
        sw, sh = self.screen
        cx, cy = ox + TASK_WIDTH // 2, oy + TASK_HEIGHT // 2
        self._send(self.pointer(np.array([cx / (sw - 1) * 2 - 1, cy / (sh - 1) * 2 - 1,
                                          -1.0])))
        assert self.host.driver is not None
        self.host.driver.wait_delivered(self._sent)
        return self.cursor() != before

    def _stable_grab(self, tries: int = 20) -> np.ndarray:
        """A grab that two consecutive grabs agree on (the page finished painting)."""
        obs = self._grab()
        for _ in range(tries):
            time.sleep(0.005)
            again = self._grab()
            if np.array_equal(obs, again):
                return again
            obs = again
        return obs

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self.step_reports(self.reports(action))

    def step_reports(self, reports: list[Any]
                     ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step that sends ``reports`` (built by the caller with the device's builders,
        e.g. by a wrapper with an action space of its own) and returns what :meth:`step`
        returns."""
        self._steps += 1
        try:
            ups, keyups = self._send(reports)
            downs = self._state.get("downs", 0)
            state, navigated = self._settle(ups, keyups)
        except BrowserTimeout as exc:
            self._restart()
            obs = self._grab()
            info = self._info(self._state, False, None)
            info.update(restarted=True, error=str(exc))
            return obs, 0.0, False, True, info
        was_done = bool(self._state.get("done"))
        self._state = state
        done = bool(state.get("done"))
        reward = float(state.get(self.reward_key) or 0.0) if done and not was_done else 0.0
        clicked = state.get("last") if state.get("downs", 0) > downs and not navigated else None
        obs = self._grab()
        truncated = not done and self._steps >= self.max_steps
        return obs, reward, done, truncated, self._info(state, navigated, clicked)

    def _restart(self) -> None:
        self.restarts += 1
        self.host.restart_browser()
        self._state = {}

    def close(self) -> None:
        if self._io is not None:
            self._io.close()
            self._io = None
        if self._sct is not None:
            self._sct.close()
            self._sct = None
        if self._own_host:
            self.host.stop()
