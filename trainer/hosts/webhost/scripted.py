"""A scripted DOM-reading policy: reads where the targets are, acts only through HID.

The teacher for pixel policies. It reads element positions through Selenium (the privileged
view a pixel policy does not have) and answers with an action of the environment's own
action space, which the environment turns into HID reports like any other. Tasks it knows:
click-test, click-test-2, click-button, click-dialog, focus-text, click-collapsible(-nodelay),
enter-text, login-user, and any task whose instruction quotes the text of the element to click.

It also plays MiniWoB++'s own environment (Selenium actions) for the side-by-side bench,
through :func:`miniwob_plan`, so both run the same plan.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from trainer.hosts.webhost.browser_env import FIXED_VOCAB, BrowserEnv, instruction_tokens
from trainer.hosts.webhost.page import TASK_HEIGHT, TASK_WIDTH

QUOTED = re.compile(r'"([^"]+)"')
CLICKABLE = "button, a, input[type=submit], input[type=button], span, div, label"


# the tasks `plan` has steps for; any other gets a guess (the quoted text, else a button)
PLANNED_TASKS = ("click-test", "click-test-2", "click-dialog", "focus-text", "click-collapsible",
                 "click-collapsible-nodelay", "enter-text", "login-user")


def plan(task: str, utterance: str) -> list[tuple[str, str]]:
    """The steps for a task: ("click", CSS selector or ``text=...``) and ("type", word)."""
    quoted = QUOTED.findall(utterance)
    if task in ("click-test", "click-test-2"):
        return [("click", "#subbtn")]
    if task == "click-dialog":
        return [("click", "button.ui-button")]
    if task == "focus-text":
        return [("click", "#tt")]
    if task in ("click-collapsible", "click-collapsible-nodelay"):
        return [("click", "#area h3"), ("click", "#subbtn")]
    if task == "enter-text" and quoted:
        return [("click", "#tt"), ("type", quoted[0]), ("click", "#subbtn")]
    if task == "login-user" and len(quoted) >= 2:
        return [("click", "#username"), ("type", quoted[0]), ("click", "#password"),
                ("type", quoted[1]), ("click", "#subbtn")]
    if quoted:
        return [("click", f"text={quoted[0]}")]
    return [("click", "button")]


def find_target(elements_of: Any, target: str) -> tuple[float, float] | None:
    """Where to click a plan's target (page pixels): a point of it no other element covers,
    its centre if it is covered everywhere; None if there is no such element."""
    if target.startswith("text="):
        want = target[5:]
        found = [e for e in elements_of(CLICKABLE) if e["text"] == want]
        found.sort(key=lambda e: e["bbox"][2] * e["bbox"][3])  # the innermost one
    else:
        found = elements_of(target)
    if not found:
        return None
    left, top, w, h = found[0]["bbox"]
    point = found[0].get("point")
    return (point[0], point[1]) if point else (left + w / 2, top + h / 2)


class PlanCursor:
    """Where a DOM teacher is in :func:`plan` for the current instruction; the plan is made
    anew whenever the instruction changes (a new episode, or a page that moved on)."""

    def __init__(self) -> None:
        self._steps: list[tuple[str, str]] = []
        self._utterance: str | None = None

    def reset(self) -> None:
        """Forget the plan (call after env.reset)."""
        self._steps, self._utterance = [], None

    def current(self, task: str, info: dict[str, Any]) -> tuple[str, str] | None:
        """The step to do now, given the last ``info`` from reset or step; None when done."""
        utterance = info.get("instruction") or ""
        if utterance != self._utterance:
            self._utterance = utterance
            self._steps = plan(task, utterance)
        return self._steps[0] if self._steps else None

    def advance(self) -> None:
        """The current step is done."""
        self._steps.pop(0)


class ScriptedPolicy:
    """Plays a :class:`BrowserEnv` (either action kind) from the page's DOM."""

    def __init__(self, env: BrowserEnv) -> None:
        self.env = env
        self.plan = PlanCursor()
        self.lost_steps = 0

    def reset(self) -> None:
        """Forget the plan (call after env.reset)."""
        self.plan.reset()
        self.lost_steps = 0

    def act(self, info: dict[str, Any]) -> Any:
        """The next action, given the last ``info`` from reset or step; `lost_steps` counts
        the episode's no-op steps taken because its plan's target is not on the page."""
        step = self.plan.current(self.env.host.task, info)
        if step is None:
            return self._noop()
        kind, arg = step
        if kind == "type":
            self.plan.advance()
            return self._type(arg)
        point = find_target(self.env.elements, arg)
        if point is None:
            self.lost_steps += 1
            return self._noop()
        tx, ty = point
        if self.env.action_kind == "absolute":
            self.plan.advance()
            return self._absolute(tx, ty, click=True)
        cx, cy = info["cursor_task"]
        dx, dy = tx - cx, ty - cy
        half = self.env.nudge.step / 2
        if abs(dx) <= max(half, 1) and abs(dy) <= max(half, 1):
            self.plan.advance()
            return 5  # click
        if abs(dx) >= abs(dy):
            return 4 if dx > 0 else 3
        return 2 if dy > 0 else 1

    def _absolute(self, tx: float, ty: float, click: bool, slot: int = 0) -> np.ndarray:
        x = float(np.clip(tx / (TASK_WIDTH - 1) * 2 - 1, -1, 1))
        y = float(np.clip(ty / (TASK_HEIGHT - 1) * 2 - 1, -1, 1))
        a = [x, y, 1.0 if click else -1.0]
        if self.env.text:
            n = self.env.vocab_size + 1
            a.append((slot + 0.5) / n * 2 - 1)
        return np.array(a, dtype=np.float32)

    def _cursor_task(self) -> tuple[int, int]:
        cx, cy = self.env.cursor()
        ox, oy = self.env.origin
        return cx - ox, cy - oy

    def _noop(self) -> Any:
        if self.env.action_kind == "nudge":
            return 0
        cx, cy = self._cursor_task()
        return self._absolute(min(max(cx, 0), TASK_WIDTH - 1),
                              min(max(cy, 0), TASK_HEIGHT - 1), click=False)

    def _type(self, word: str) -> Any:
        vocab = self.env.vocabulary()
        if word not in vocab:
            raise ValueError(f"word {word!r} is not in the typing vocabulary {vocab}")
        slot = vocab.index(word) + 1
        if self.env.action_kind == "nudge":
            return self.env.nudge.n + slot - 1
        cx, cy = self._cursor_task()
        return self._absolute(min(max(cx, 0), TASK_WIDTH - 1),
                              min(max(cy, 0), TASK_HEIGHT - 1), click=False, slot=slot)


def play_episode(env: BrowserEnv, policy: ScriptedPolicy, seed: int | None = None
                 ) -> tuple[float, int, dict[str, Any]]:
    """One episode; (return, steps, last info)."""
    _, info = env.reset(seed=seed)
    policy.reset()
    total, steps = 0.0, 0
    while True:
        _, reward, terminated, truncated, info = env.step(policy.act(info))
        total += reward
        steps += 1
        if terminated or truncated:
            return total, steps, info


__all__ = ["FIXED_VOCAB", "PLANNED_TASKS", "ScriptedPolicy", "find_target",
           "instruction_tokens", "play_episode", "plan"]
