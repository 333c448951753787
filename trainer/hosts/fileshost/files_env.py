"""FilesEnv: a file task on the real PCManFM host, seen through the screen, played through HID.

Observations are the captured X screen (the file manager's whole window) through the
device's own preprocess (:func:`shaders.preprocess.preprocess_frame`), resized to
``obs_size`` (default 120x160, area filter).

Actions, every one turned into HID reports by the device's builders and written to the
gadget's nodes, which the host's HID driver delivers to X (the deployment path):

- ``Box(-1, 1, (3,))``: x, y over the whole screen and a click flag (> 0 clicks), through
  :class:`device.hid.mapping.AbsolutePointerMapping` with ``button="click"``: exactly the
  action of a device whose sink is the absolute mouse (``mapping = "absolute"``).
- with ``text=True``, ``Box(-1, 1, (4,))``: the 4th value picks a key from the interval cut
  into ``1 + len(KEYS) + token_slots`` equal parts: nothing, then :data:`KEYS` (``<Ctrl>``
  holds Left Control over this step's click, for a multiple selection), then the names the
  instruction gives (typed, US layout). Keys are sent after the pointer's reports, except
  ``<Ctrl>``, which is pressed before the click and released after it.

Each reset makes a fresh tree and file manager for the seed and parks the pointer at the
screen's centre. A step writes the reports, waits until the driver injected them and the
screen stops changing, then reads the tree: the reward is 1 on the step the task is done
(the tree is the expected tree and, for the open and select tasks, the window shows it),
``terminated`` then; ``truncated`` at ``max_steps``.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from device.hid.mapping import AbsolutePointerMapping
from device.hid.reports import KeyboardReport
from shaders.preprocess import check_filter, preprocess_frame
from trainer.hosts.fileshost.files_host import FilesHost
from trainer.hosts.fileshost.tasks import TEXT_TASKS
from trainer.hosts.webhost.gadget_io import GadgetWriters, grab_region, open_screen
from trainer.hosts.webhost.keyboard_text import text_reports

LEFT_CTRL = 0x01  # modifier bit 0 = usage 0xE0
KEYS = ("<Enter>", "<Escape>", "<Ctrl+A>", "<Ctrl>")
SETTLE_MIN_S = 0.08  # the file manager handles the input after it is injected
SETTLE_MAX_S = 2.0
STABLE_GAP_S = 0.04


def key_reports(key: str) -> list[KeyboardReport]:
    """The reports of one entry of :data:`KEYS` but ``<Ctrl>`` (a tap of the key)."""
    if key == "<Ctrl+A>":
        return [KeyboardReport(modifiers=LEFT_CTRL), KeyboardReport(LEFT_CTRL, (0x04,)),
                KeyboardReport(modifiers=LEFT_CTRL), KeyboardReport()]
    return text_reports(key)


class FilesEnv(gym.Env):
    """A FilesEnv ``task`` on a :class:`FilesHost`, started here unless ``host`` is given
    (then the task is the host's)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str | None = None, *, text: bool | None = None,
                 token_slots: int = 4, obs_size: tuple[int, int] = (120, 160),
                 filter: str = "area", max_steps: int = 30, host: FilesHost | None = None,
                 display: str | None = None, mode: str = "640x480x24",
                 render_mode: str | None = None) -> None:
        if not 1 <= max_steps <= 10_000:
            raise ValueError(f"max_steps = {max_steps}: out of range 1..10000")
        if not 0 <= token_slots <= 16:
            raise ValueError(f"token_slots = {token_slots}: out of range 0..16")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}: must be None or 'rgb_array'")
        if len(obs_size) != 2 or not all(8 <= v <= 2048 for v in obs_size):
            raise ValueError(f"obs_size = {obs_size!r}: two sizes in 8..2048")
        if host is not None and task is not None and task != host.task:
            raise ValueError(f"task = {task!r}: the given host plays {host.task!r}")
        self._own_host = host is None
        self.host = host if host is not None else FilesHost(task or "select-file", mode=mode,
                                                            display=display)
        if text is None:
            text = self.host.task in TEXT_TASKS
        if not text and self.host.task in TEXT_TASKS:
            raise ValueError(f"text = False: task {self.host.task!r} needs the keyboard "
                             "(text=True)")
        self.filter = check_filter(filter)
        self.text, self.token_slots = text, token_slots
        self.max_steps, self.render_mode = max_steps, render_mode
        self.obs_size = tuple(obs_size)
        self.pointer = AbsolutePointerMapping(button="click")
        self.n_keys = (1 + len(KEYS) + token_slots) if text else 0
        self.observation_space = spaces.Box(0, 255, (*self.obs_size, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (4 if text else 3,), np.float32)
        self._io: GadgetWriters | None = None
        self._sct: Any = None
        self._steps = 0
        self._done = False
        try:
            if self._own_host:
                self.host.start()
            self.screen = (self.host.mode.width, self.host.mode.height)
            assert self.host.driver is not None
            self._io = GadgetWriters(self.host.driver, self.screen)
            self._sct = open_screen(self.host.display)
        except BaseException:
            self.close()
            raise

    # -- what the keys and words are now ---------------------------------------------------

    def vocabulary(self) -> list[str]:
        """What the 4th action value picks now (after "nothing"): the keys, then the names
        of the instruction (empty strings for unused slots)."""
        if not self.text:
            return []
        words = list(self.host.episode.words if self.host.episode else ())[:self.token_slots]
        return [*KEYS, *words, *[""] * (self.token_slots - len(words))]

    def key_value(self, entry: str | None) -> float:
        """The 4th action value that picks ``entry`` (None: nothing); ValueError if absent."""
        if entry is None:
            slot = 0
        else:
            vocab = self.vocabulary()
            if entry not in vocab:
                raise ValueError(f"key = {entry!r}: not among {vocab}")
            slot = vocab.index(entry) + 1
        return (slot + 0.5) / self.n_keys * 2 - 1

    def pointer_value(self, x: float, y: float) -> tuple[float, float]:
        """The action's x, y for screen pixel (x, y)."""
        w, h = self.screen
        return (float(np.clip(x / (w - 1) * 2 - 1, -1, 1)),
                float(np.clip(y / (h - 1) * 2 - 1, -1, 1)))

    # -- actions ---------------------------------------------------------------------------

    def reports(self, action: Any) -> list[Any]:
        """The HID reports ``action`` becomes, in order (ValueError for a bad action)."""
        arr = np.asarray(action, dtype=np.float64).reshape(-1)
        if arr.shape != self.action_space.shape:
            raise ValueError(f"action has shape {arr.shape}, expected {self.action_space.shape}")
        if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
            raise ValueError(f"action = {arr.tolist()}: each value must be in -1..1")
        pointer = list(self.pointer(arr[:3]))
        if not self.text:
            return pointer
        slot = min(int((arr[3] + 1) / 2 * self.n_keys), self.n_keys - 1) - 1
        if slot < 0:
            return pointer
        entry = self.vocabulary()[slot]
        if entry == "<Ctrl>":
            return [KeyboardReport(modifiers=LEFT_CTRL), *pointer, KeyboardReport()]
        if not entry:
            return pointer
        return pointer + (key_reports(entry) if entry in KEYS else text_reports(entry))

    def cursor(self) -> tuple[int, int]:
        """The host's cursor in screen pixels."""
        assert self.host.driver is not None
        return self.host.driver.host.x, self.host.driver.host.y

    # -- observations ----------------------------------------------------------------------

    def _screen(self) -> np.ndarray:
        w, h = self.screen
        return grab_region(self._sct, 0, 0, w, h)

    def _observe(self, frame: np.ndarray) -> np.ndarray:
        h, w = self.obs_size
        return preprocess_frame(frame, h, w, None, self.filter)[..., :3]

    def settle(self) -> np.ndarray:
        """Wait until the screen stops changing (at most :data:`SETTLE_MAX_S`); the screen."""
        time.sleep(SETTLE_MIN_S)
        deadline = time.monotonic() + SETTLE_MAX_S
        frame = self._screen()
        while time.monotonic() < deadline:
            time.sleep(STABLE_GAP_S)
            again = self._screen()
            if np.array_equal(frame, again):
                return again
            frame = again
        return frame

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._screen()[..., :3]

    # -- the episode -----------------------------------------------------------------------

    def _info(self) -> dict[str, Any]:
        ep = self.host.episode
        assert ep is not None
        return {"task": ep.task, "instruction": ep.instruction, "seed": self.host.seed,
                "cursor": self.cursor(), "steps": self._steps}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        episode_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.host.new_episode(episode_seed)
        self._steps, self._done = 0, False
        w, h = self.screen
        self._send(list(self.pointer(np.array([*self.pointer_value(w // 2, h // 2), -1.0]))))
        return self._observe(self.settle()), self._info()

    def _send(self, reports: list[Any]) -> None:
        """Write ``reports``, one run of the same HID function at a time, each run delivered
        before the next is written: the functions are separate endpoints, which the host
        polls in no fixed order, so Control pressed on the keyboard is down before the
        mouse's click only if the click is sent after the press arrived."""
        assert self._io is not None and self.host.driver is not None
        run: list[Any] = []
        for r in [*reports, None]:
            if run and (r is None or r.function is not run[-1].function):
                self._io.send(run)
                self.host.driver.wait_delivered(self._io.sent)
                run = []
            if r is not None:
                run.append(r)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self.step_reports(self.reports(action))

    def step_reports(self, reports: list[Any]
                     ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step that sends ``reports`` and returns what :meth:`step` returns."""
        if self.host.episode is None:
            raise RuntimeError("FilesEnv.step before reset")
        self._steps += 1
        self._send(reports)
        frame = self.settle()
        done = self.host.done()
        reward = 1.0 if done and not self._done else 0.0
        self._done = self._done or done
        truncated = not done and self._steps >= self.max_steps
        return self._observe(frame), reward, done, truncated, self._info()

    def close(self) -> None:
        if self._io is not None:
            self._io.close()
            self._io = None
        if self._sct is not None:
            self._sct.close()
            self._sct = None
        if self._own_host:
            self.host.stop()
