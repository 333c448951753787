"""A multi-step MiniWoB++ form as a discrete typing / clicking / scrolling environment.

:class:`FormEnv` wraps a :class:`BrowserEnv` (``task`` observation, MiniWoB++'s own reward)
and replaces its action space with ``Discrete(1 + cols * rows + value_slots + 2)``, each
action made into HID reports by the device's builders and sent through the gadget nodes:

=======================  ==========  =================================================
actions                  kind        HID reports
=======================  ==========  =================================================
0                        ``wait``    none (the step only looks again)
1 .. cols*rows           ``click``   absolute move + left press + release at the centre
                                     of one cell of a ``cols x rows`` grid over the task
                                     area (row-major from the top left)
next ``value_slots``     ``type``    boot-keyboard reports typing the instruction's k-th
                                     quoted value (``"..."``), one press + release per
                                     character; an absent value types nothing
last two                 ``scroll``  one relative-mouse report with wheel -1 (down), +1
                                     (up), at the pointer
=======================  ==========  =================================================

Each reset takes the keyboard focus off whatever element kept it from the last episode
(BrowserEnv's ``blur``): MiniWoB++ starts a new problem on the same page, so a field or button
focused when the last episode ended would otherwise start the next one focused, ring drawn,
and the first observation would depend on how the last episode ended.

The thesis's BrowserEnv form-filling study routes between units specialised in text input,
button interaction and scrolling; :data:`UNITS` names those three kinds and
:meth:`FormEnv.unit_actions` gives each unit's actions (its kind and ``wait``), which the
routing bench uses as the specialists' action sets.

:class:`FormTeacher` plays the form from the DOM (the scripted teacher's plan and targets),
answering with this env's actions, so a demonstration goes through HID like any other.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from device.hid.reports import RelMouseReport
from trainer.hosts.webhost.browser_env import BrowserEnv
from trainer.hosts.webhost.keyboard_text import text_reports
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH
from trainer.hosts.webhost.scripted import QUOTED, PlanCursor, find_target
from trainer.hosts.webhost.web_host import WebHost

WAIT = 0
UNITS = ("typing", "clicking", "scrolling")
KIND_UNIT = {"type": "typing", "click": "clicking", "scroll": "scrolling"}


def instruction_values(utterance: str, slots: int) -> list[str]:
    """The instruction's quoted values, first ``slots`` of them ('' for absent ones)."""
    values = QUOTED.findall(utterance or "")[:slots]
    return values + [""] * (slots - len(values))


class FormEnv(gym.Wrapper):
    """A MiniWoB++ form ``task`` (default login-user) with typing, clicking and scrolling
    actions; BrowserEnv's keyword arguments (``host``, ``display``, ``max_steps``,
    ``reward``, ``obs_size``, ``filter``) pass through."""

    def __init__(self, task: str | None = "login-user", *, grid: tuple[int, int] = (4, 10),
                 value_slots: int = 2, obs_size: tuple[int, int] | None = (105, 80),
                 filter: str = "area", max_steps: int = 20, reward: str = "raw",
                 host: WebHost | None = None, display: str | None = None) -> None:
        cols, rows = grid
        if not (1 <= cols <= TASK_WIDTH and 1 <= rows <= TASK_HEIGHT):
            raise ValueError(f"grid = {grid}: columns must be in 1..{TASK_WIDTH}, rows in "
                             f"1..{TASK_HEIGHT}")
        if not 1 <= value_slots <= 8:
            raise ValueError(f"value_slots = {value_slots}: out of range 1..8")
        if task is None and host is None:
            task = "login-user"
        super().__init__(BrowserEnv(task, observation="task", action="absolute",
                                    obs_size=obs_size, filter=filter, max_steps=max_steps,
                                    reward=reward, host=host, display=display, blur=True))
        self.grid, self.value_slots = (cols, rows), value_slots
        self.n_clicks = cols * rows
        self.kinds = (["wait"] + ["click"] * self.n_clicks + ["type"] * value_slots
                      + ["scroll"] * 2)
        self.action_space = spaces.Discrete(len(self.kinds))
        self._instruction = ""

    @property
    def browser(self) -> BrowserEnv:
        """The BrowserEnv underneath (its host, cursor, elements)."""
        return self.env  # type: ignore[return-value]

    # -- the action set ------------------------------------------------------------------

    def kind(self, action: int) -> str:
        """``wait``, ``click``, ``type`` or ``scroll``."""
        return self.kinds[self._check(action)]

    def unit_actions(self, unit: str) -> list[int]:
        """The actions of one of :data:`UNITS`: ``wait`` and every action of its kind."""
        if unit not in UNITS:
            raise ValueError(f"unit = {unit!r}: must be one of {', '.join(UNITS)}")
        return [WAIT] + [a for a, k in enumerate(self.kinds) if KIND_UNIT.get(k) == unit]

    def cell_centre(self, cell: int) -> tuple[float, float]:
        """Task-area pixel at the centre of grid cell ``cell`` (0-based, row-major)."""
        cols, rows = self.grid
        c, r = cell % cols, cell // cols
        return (c + 0.5) * TASK_WIDTH / cols, (r + 0.5) * TASK_HEIGHT / rows

    def click_action(self, x: float, y: float, bbox: list[float] | None = None) -> int:
        """The click action nearest task pixel (x, y), among cells whose centre lies inside
        ``bbox`` [left, top, width, height] when any does."""
        centres = np.array([self.cell_centre(i) for i in range(self.n_clicks)])
        dist = np.hypot(centres[:, 0] - x, centres[:, 1] - y)
        if bbox is not None:
            left, top, w, h = bbox
            inside = ((centres[:, 0] >= left) & (centres[:, 0] < left + w)
                      & (centres[:, 1] >= top) & (centres[:, 1] < top + h))
            dist = np.where(inside, dist, dist + 1e6)
        return 1 + int(np.argmin(dist))

    def values(self) -> list[str]:
        """What the typing actions type now (the current instruction's quoted values)."""
        return instruction_values(self._instruction, self.value_slots)

    def type_action(self, value: str) -> int:
        """The typing action that types ``value`` (ValueError if it is not one)."""
        values = self.values()
        if value not in values:
            raise ValueError(f"value {value!r} is not one of the instruction's values {values}")
        return 1 + self.n_clicks + values.index(value)

    def _check(self, action: Any) -> int:
        a = int(np.asarray(action).reshape(()))
        if not 0 <= a < self.action_space.n:
            raise ValueError(f"action = {a}: out of range 0..{self.action_space.n - 1}")
        return a

    def reports(self, action: Any) -> list[Any]:
        """The HID reports ``action`` becomes, in order (ValueError for a bad action)."""
        a = self._check(action)
        kind = self.kinds[a]
        if kind == "click":
            x, y = self.cell_centre(a - 1)
            return self.browser.reports(np.array([x / (TASK_WIDTH - 1) * 2 - 1,
                                                  y / (TASK_HEIGHT - 1) * 2 - 1, 1.0]))
        if kind == "type":
            value = self.values()[a - 1 - self.n_clicks]
            return text_reports(value) if value else []
        if kind == "scroll":
            return [RelMouseReport(wheel=-1 if a == len(self.kinds) - 2 else 1)]
        return []

    # -- Gymnasium -----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._instruction = info.get("instruction") or ""
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = self.browser.step_reports(self.reports(action))
        self._instruction = info.get("instruction") or self._instruction
        info["kind"] = self.kinds[int(np.asarray(action).reshape(()))]
        return obs, reward, term, trunc, info


class FormTeacher:
    """Plays a :class:`FormEnv` from the page's DOM: the scripted teacher's plan
    (:func:`trainer.hosts.webhost.scripted.plan`), its click targets mapped to grid cells and its
    words to typing actions. Never scrolls (the forms it knows fit the task area)."""

    def __init__(self, env: FormEnv) -> None:
        self.env = env
        self.plan = PlanCursor()

    def reset(self) -> None:
        """Forget the plan (call after env.reset)."""
        self.plan.reset()

    def act(self, info: dict[str, Any]) -> int:
        """The next action, given the last ``info`` from reset or step."""
        step = self.plan.current(self.env.browser.host.task, info)
        if step is None:
            return WAIT
        self.plan.advance()
        kind, arg = step
        if kind == "type":
            return self.env.type_action(arg)
        elements = self.env.browser.elements
        point = find_target(elements, arg)
        if point is None:
            return WAIT
        found = [] if arg.startswith("text=") else elements(arg)
        return self.env.click_action(*point, found[0]["bbox"] if found else None)


def play_form_episode(env: FormEnv, teacher: FormTeacher, seed: int | None = None
                      ) -> tuple[float, list[tuple[np.ndarray, int]], dict[str, Any]]:
    """One teacher episode; (return, [(observation, action)], last info)."""
    obs, info = env.reset(seed=seed)
    teacher.reset()
    total, pairs = 0.0, []
    while True:
        action = teacher.act(info)
        pairs.append((obs, action))
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        if terminated or truncated:
            return total, pairs, info


__all__ = ["KIND_UNIT", "UNITS", "WAIT", "FormEnv", "FormTeacher",
           "instruction_values", "play_form_episode"]
