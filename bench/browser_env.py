"""BrowserEnv beside MiniWoB++'s own environment on the same tasks and machine.

MiniWoB++'s ``miniwob`` gymnasium environment drives headless Chromium through chromedriver
and observes by Selenium screenshots (plus its DOM extraction every step); BrowserEnv shows
the task in Chromium on Xvfb, observes by grabbing the X screen through the device's
preprocess and acts only through HID reports delivered by the host's HID driver. Both use
Debian's chromium and chromium-driver and the package's local task pages (no network).

Per task, in ``--rounds`` interleaved rounds (the two sides alternate which goes first; each
side starts its browser for the round and stops it after, so one browser runs at a time):
environment steps/s over ``--steps`` steps from a reset with seed 0 for no-op steps
(MiniWoB's NONE action, BrowserEnv's absolute pointer report at the current position) and for
click steps (a click on the instruction bar, which no task reacts to: MiniWoB's
CLICK_COORDS, BrowserEnv's pointer report with a click, after which it waits until the page
saw the release and the frame holding its response is on the X screen); the figures are the
medians over rounds. Then the scripted DOM policy's success rate over ``--episodes``
episodes (seeds 100..) through each (the same plan and targets; MiniWoB acts by Selenium
CLICK_COORDS / TYPE_TEXT, BrowserEnv by HID). ``mark_timeouts`` counts BrowserEnv steps whose
frame did not reach the screen within the settle timeout (0: no step returned a stale frame).

    .venv/bin/python -m bench.browser_env [--tasks click-test,click-button,enter-text]
        [--episodes 10] [--steps 30] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import numpy as np

from bench.common import RESULTS, table, write_result
from trainer.hosts.webhost.chromium import CHROMEDRIVER, CHROMIUM
from trainer.hosts.webhost.page import ELEMENTS_JS

# a click on the instruction bar: a click every task ignores, so the episode goes on
QUERY_POINT = (80.0, 20.0)
TASKS = ("click-test", "click-button", "focus-text", "click-dialog", "enter-text")


def _rate(step: Any, reset: Any, steps: int) -> float:
    reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - t0)


class MiniWoBRun:
    """MiniWoB++'s own env for one task, with the scripted plan played by Selenium actions."""

    def __init__(self, task: str) -> None:
        import gymnasium as gym
        import miniwob  # noqa: F401 - registers the envs
        from miniwob.action import ActionTypes

        gym.register_envs(miniwob)
        os.environ["MINIWOB_CHROME_BINARY"] = CHROMIUM
        os.environ["MINIWOB_CHROMEDRIVER"] = CHROMEDRIVER
        self.types = ActionTypes
        self.task = task
        self.env = gym.make(f"miniwob/{task}-v1")
        self.obs, self.info = self.env.reset(seed=0)

    def elements(self, selector: str) -> list[dict[str, Any]]:
        return self.env.unwrapped.instance.driver.execute_script(ELEMENTS_JS, selector)

    def noop(self) -> None:
        self.env.step(self.env.unwrapped.create_action(self.types.NONE))

    def reset(self, seed: int = 0) -> None:
        self.obs, self.info = self.env.reset(seed=seed)

    def click(self) -> None:
        xy = np.array(QUERY_POINT, np.float32)
        self.env.step(self.env.unwrapped.create_action(self.types.CLICK_COORDS, coords=xy))

    def episode(self, seed: int) -> tuple[float, int]:
        from trainer.hosts.webhost.scripted import find_target, plan

        self.reset(seed)
        total, steps = 0.0, 0
        for kind, arg in plan(self.task, self.obs["utterance"]):
            if kind == "type":
                action = self.env.unwrapped.create_action(self.types.TYPE_TEXT, text=arg)
            else:
                point = find_target(self.elements, arg)
                if point is None:
                    break
                xy = np.array(point, np.float32)
                action = self.env.unwrapped.create_action(self.types.CLICK_COORDS, coords=xy)
            self.obs, reward, terminated, truncated, _ = self.env.step(action)
            total += reward
            steps += 1
            if terminated or truncated:
                break
        return total, steps

    def close(self) -> None:
        self.env.close()


class BrowserEnvRun:
    """BrowserEnv for one task on its own host, the scripted policy acting through HID."""

    def __init__(self, task: str) -> None:
        from trainer.hosts.webhost.browser_env import BrowserEnv
        from trainer.hosts.webhost.scripted import ScriptedPolicy

        self.env = BrowserEnv(task, action="absolute", text=True, max_steps=10)
        self.policy = ScriptedPolicy(self.env)
        self.reset()

    def reset(self, seed: int = 0) -> None:
        self.env.reset(seed=seed)

    def noop(self) -> None:
        ox, oy = self.env.origin
        cx, cy = self.env.cursor()
        x = (cx - ox) / 159 * 2 - 1
        y = (cy - oy) / 209 * 2 - 1
        self.env.step(np.array([x, y, -1.0, -1.0], np.float32))

    def click(self) -> None:
        x, y = (v / (n - 1) * 2 - 1 for v, n in zip(QUERY_POINT, (160, 210), strict=True))
        self.env.step(np.array([x, y, 1.0, -1.0], np.float32))

    def episode(self, seed: int) -> tuple[float, int]:
        from trainer.hosts.webhost.scripted import play_episode

        ret, steps, _ = play_episode(self.env, self.policy, seed=seed)
        return ret, steps

    def close(self) -> None:
        self.env.close()


def rates(cls: type, task: str, steps: int) -> dict[str, float]:
    """One round for one side: start, no-op and click steps/s from a seed-0 reset, stop."""
    t0 = time.perf_counter()
    run = cls(task)
    startup = time.perf_counter() - t0
    try:
        out = {"steps_per_s": _rate(run.noop, run.reset, steps),
               "click_steps_per_s": _rate(run.click, run.reset, steps), "startup_s": startup}
        if isinstance(run, BrowserEnvRun):
            out["mark_timeouts"] = run.env.mark_timeouts
        return out
    finally:
        run.close()


def scripted(cls: type, task: str, episodes: int) -> dict[str, Any]:
    """The scripted DOM policy over ``episodes`` episodes (seeds 100..)."""
    run = cls(task)
    try:
        wins, n_steps, t_play = 0, 0, time.perf_counter()
        for i in range(episodes):
            ret, n = run.episode(seed=100 + i)
            wins += ret > 0
            n_steps += n
        t_play = time.perf_counter() - t_play
        extra = {"mark_timeouts": run.env.mark_timeouts} if isinstance(run, BrowserEnvRun) else {}
    finally:
        run.close()
    return {"success": wins / episodes, "episodes": episodes, "play_steps": n_steps,
            "play_s_per_episode": round(t_play / episodes, 3), **extra}


def measure(task: str, episodes: int, steps: int, rounds: int) -> dict[str, Any]:
    """Both sides on one task: interleaved rate rounds (medians), then the scripted policy."""
    sides = {"miniwob": MiniWoBRun, "browser_env": BrowserEnvRun}
    samples: dict[str, list[dict[str, float]]] = {k: [] for k in sides}
    for r in range(rounds):
        order = list(sides) if r % 2 == 0 else list(sides)[::-1]
        for name in order:
            samples[name].append(rates(sides[name], task, steps))
    out: dict[str, Any] = {}
    for name, cls in sides.items():
        got = samples[name]
        out[name] = {key: round(statistics.median(s[key] for s in got), 2)
                     for key in ("steps_per_s", "click_steps_per_s", "startup_s")}
        out[name]["rounds"] = {key: [round(s[key], 2) for s in got]
                               for key in ("steps_per_s", "click_steps_per_s")}
        if name == "browser_env":
            out[name]["rate_mark_timeouts"] = sum(s["mark_timeouts"] for s in got)
        out[name].update(scripted(cls, task, episodes))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated MiniWoB++ tasks")
    p.add_argument("--episodes", type=int, default=10, help="scripted episodes per task")
    p.add_argument("--steps", type=int, default=30, help="steps per rate sample")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rate rounds (median)")
    args = p.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    results: dict[str, Any] = {}
    rows = []
    for task in tasks:
        both = measure(task, args.episodes, args.steps, args.rounds)
        mw, be = both["miniwob"], both["browser_env"]
        results[task] = {"miniwob": mw, "browser_env": be,
                         "speedup": round(be["steps_per_s"] / mw["steps_per_s"], 2),
                         "click_speedup": round(be["click_steps_per_s"]
                                                / mw["click_steps_per_s"], 2)}
        rows.append([task, mw["steps_per_s"], be["steps_per_s"], results[task]["speedup"],
                     mw["click_steps_per_s"], be["click_steps_per_s"],
                     results[task]["click_speedup"],
                     f"{mw['success']:.0%}", f"{be['success']:.0%}",
                     f"{mw['play_s_per_episode']:.3f}", f"{be['play_s_per_episode']:.3f}"])
        print(f"{task}: {results[task]}", flush=True)
    md = table(["task", "MiniWoB no-op steps/s", "BrowserEnv no-op steps/s", "speedup",
                "MiniWoB click steps/s", "BrowserEnv click steps/s", "speedup",
                "MiniWoB scripted success", "BrowserEnv scripted success",
                "MiniWoB s/episode", "BrowserEnv s/episode"], rows)
    print(md)
    path = write_result("browser_env", {"config": vars(args), "tasks": results})
    (RESULTS / "browser_env.md").write_text(md + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
