"""The catcher family: catch the good falling objects with a paddle, dodge the bad ones.

The arena is ``cols`` x ``rows`` cells; the paddle, ``paddle_width`` cells wide, moves along
the bottom row. Each step a new object appears in the top row with probability
``spawn_prob`` (bad with probability ``bad_fraction``), and every ``fall_interval`` steps all
objects fall one row. An object reaching the paddle row is caught if the paddle is under it:
a good one pays ``catch_reward``, a bad one costs ``bad_penalty`` and a life unless the
shield is up. A good object that reaches the floor uncaught costs ``miss_penalty`` (and a
life where ``miss_costs_life``).

Actions, ``MultiDiscrete([5, 2, 2])``: arrow 3 left / 4 right move the paddle one cell
(arrows 0-2 leave it); button A dashes (the move is ``dash`` cells instead of one); button B
raises the shield for ``shield_steps`` steps, after which it needs ``shield_cooldown`` steps
to recharge.

Terminated when the lives run out or after ``catch_goal`` catches (0: no goal); truncated at
``MAX_STEPS``. ``survival_reward`` is paid every step.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from trainer.lab.craft.families.base import (
    ARROW_LEFT,
    ARROW_NONE,
    ARROW_RIGHT,
    Canvas,
    CraftEnv,
    Region,
    action,
    check_colours,
    check_known,
    colour,
    fit_cell,
    param_float,
    param_int,
)
from trainer.lab.craft.interface import Family, PrivilegedPolicy

NAME = "catcher"
PARAMS = ("cols", "rows", "paddle_width", "spawn_prob", "bad_fraction", "fall_interval",
          "lives", "dash", "shield_steps", "shield_cooldown", "miss_costs_life", "catch_goal",
          "catch_reward", "bad_penalty", "miss_penalty", "survival_reward", "colours")
LIMITS = {"cols": (6, 20), "rows": (8, 20), "paddle_width": (1, 5), "spawn_prob": (0.05, 0.6),
          "bad_fraction": (0.0, 0.7), "fall_interval": (1, 4), "lives": (1, 5), "dash": (1, 4),
          "shield_steps": (0, 10), "shield_cooldown": (0, 60), "catch_goal": (0, 200),
          "catch_reward": (0.1, 5.0), "bad_penalty": (0.0, 5.0), "miss_penalty": (0.0, 5.0),
          "survival_reward": (0.0, 0.1)}
COLOUR_NAMES = ("background", "good", "bad", "paddle", "shield", "lives")
EMPTY, GOOD, BAD = 0, 1, 2


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """One catcher variant's parameters, drawn from ``rng`` alone."""
    cols = int(rng.integers(6, 21))
    shield = int(rng.integers(0, 6)) if rng.random() < 0.6 else 0
    return {
        "cols": cols,
        "rows": int(rng.integers(8, 21)),
        "paddle_width": int(rng.integers(1, min(5, cols // 3) + 1)),
        "spawn_prob": float(np.round(rng.uniform(0.05, 0.4), 3)),
        "bad_fraction": float(np.round(rng.uniform(0.0, 0.5), 3)),
        "fall_interval": int(rng.integers(1, 4)),
        "lives": int(rng.integers(1, 6)),
        "dash": int(rng.integers(1, 4)),
        "shield_steps": shield,
        "shield_cooldown": int(rng.integers(5, 41)) if shield else 0,
        "miss_costs_life": bool(rng.random() < 0.5),
        "catch_goal": 0 if rng.random() < 0.7 else int(rng.integers(20, 101)),
        "catch_reward": float(np.round(rng.uniform(0.5, 2.0), 3)),
        "bad_penalty": float(np.round(rng.uniform(0.0, 2.0), 3)),
        "miss_penalty": float(np.round(rng.uniform(0.0, 1.0), 3)),
        "survival_reward": float(np.round(rng.uniform(0.0, 0.02), 4))
        if rng.random() < 0.5 else 0.0,
        "colours": {"background": colour(rng, 0, 50), "good": colour(rng, 120),
                    "bad": colour(rng, 120), "paddle": colour(rng, 100),
                    "shield": colour(rng, 150), "lives": colour(rng, 100)},
    }


def check_variant_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """``params`` checked against the family's ranges (one ValueError line otherwise)."""
    check_known(params, NAME, PARAMS)
    p: dict[str, Any] = {}
    for name in ("cols", "rows", "paddle_width", "fall_interval", "lives", "dash",
                 "shield_steps", "shield_cooldown", "catch_goal"):
        p[name] = param_int(params, NAME, name, *LIMITS[name])
    for name in ("spawn_prob", "bad_fraction", "catch_reward", "bad_penalty", "miss_penalty",
                 "survival_reward"):
        p[name] = param_float(params, NAME, name, *LIMITS[name])
    if p["paddle_width"] > p["cols"]:
        raise ValueError(f"{NAME} parameter paddle_width = {p['paddle_width']}: wider than "
                         f"cols = {p['cols']}")
    if not isinstance(params.get("miss_costs_life"), bool):
        raise ValueError(f"{NAME} parameter miss_costs_life = {params.get('miss_costs_life')!r}:"
                         " expected true/false")
    p["miss_costs_life"] = params["miss_costs_life"]
    p["colours"] = check_colours(params.get("colours"), NAME, COLOUR_NAMES)
    return p


class CatcherEnv(CraftEnv):
    """One catcher variant (rules and actions: the module docstring).

    State the privileged agent reads: ``grid`` (rows x cols: 0 empty, 1 good, 2 bad; row 0 the
    top, objects in the last row are at the paddle), ``paddle`` (its left cell), ``lives``,
    ``shield`` (steps it stays up), ``cooldown``, ``tick`` (steps since the last fall)."""

    def __init__(self, params: Mapping[str, Any]) -> None:
        p = check_variant_params(params)
        super().__init__(p)
        self.p = p
        self.rows, self.cols = p["rows"], p["cols"]
        self.grid = np.zeros((self.rows, self.cols), dtype=np.int8)
        self.paddle = 0
        self.lives = p["lives"]
        self.shield = 0
        self.cooldown = 0
        self.tick = 0
        self.caught = 0
        c = p["colours"]
        empty = [min(255, v + 20) for v in c["background"]]
        # palette: 0 background, 1 empty, 2 good, 3 bad, 4 paddle, 5 shielded paddle, 6 lives
        palette = np.array([c["background"], empty, c["good"], c["bad"], c["paddle"],
                            c["shield"], c["lives"]], dtype=np.uint8)
        cell = fit_cell(self.rows + 2, self.cols, 84, 84)
        left = (84 - self.cols * cell) // 2
        top = (84 - (self.rows + 2) * cell) // 2
        gap = 1 if cell >= 4 else 0
        self.canvas = Canvas(palette, [
            Region(1, self.cols, top, left, cell, gap),  # status: lives and shield charge
            Region(self.rows, self.cols, top + cell, left, cell, gap),
            Region(1, self.cols, top + (self.rows + 1) * cell, left, cell, gap),  # paddle
        ])
        self._lut = np.array([1, 2, 3], dtype=np.intp)

    def _new_episode(self) -> None:
        self.grid[:] = EMPTY
        self.paddle = (self.cols - self.p["paddle_width"]) // 2
        self.lives = self.p["lives"]
        self.shield = 0
        self.cooldown = 0
        self.tick = 0
        self.caught = 0

    def _advance(self, arrow: int, a: int, b: int) -> tuple[float, bool]:
        p = self.p
        reward = p["survival_reward"]
        move = p["dash"] if a else 1
        if arrow == ARROW_LEFT:
            self.paddle = max(0, self.paddle - move)
        elif arrow == ARROW_RIGHT:
            self.paddle = min(self.cols - p["paddle_width"], self.paddle + move)
        if self.shield:
            self.shield -= 1
        elif self.cooldown:
            self.cooldown -= 1
        if b and p["shield_steps"] and not self.shield and not self.cooldown:
            self.shield = p["shield_steps"]
            self.cooldown = p["shield_cooldown"]
        self.tick += 1
        if self.tick >= p["fall_interval"]:
            self.tick = 0
            reward += self._fall()
        if self.np_random.random() < p["spawn_prob"]:
            col = int(self.np_random.integers(self.cols))
            self.grid[0, col] = BAD if self.np_random.random() < p["bad_fraction"] else GOOD
        if p["catch_goal"] and self.caught >= p["catch_goal"] and self.lives > 0:
            self.won = True
            return reward, True
        return reward, self.lives <= 0

    def _fall(self) -> float:
        """Objects in the paddle row land (caught or missed), then everything falls a row."""
        p = self.p
        reward = 0.0
        last = self.grid[-1]
        under = np.zeros(self.cols, dtype=bool)
        under[self.paddle:self.paddle + p["paddle_width"]] = True
        caught_good = int(((last == GOOD) & under).sum())
        hit_bad = int(((last == BAD) & under).sum())
        missed = int(((last == GOOD) & ~under).sum())
        self.caught += caught_good
        reward += caught_good * p["catch_reward"]
        if hit_bad and not self.shield:
            reward -= hit_bad * p["bad_penalty"]
            self.lives -= hit_bad
        if missed:
            reward -= missed * p["miss_penalty"]
            if p["miss_costs_life"]:
                self.lives -= missed
        self.grid[1:] = self.grid[:-1].copy()
        self.grid[0] = EMPTY
        return reward

    def _info(self) -> dict[str, Any]:
        return {"steps": self.steps, "success": self.won, "lives": self.lives,
                "caught": self.caught}

    def _draw(self) -> np.ndarray:
        status, field, paddle_row = self.canvas.views
        status[:] = 0
        status[0, :min(self.lives, self.cols)] = 6
        if self.p["shield_steps"] and not self.shield and not self.cooldown:
            status[0, -1] = 5  # the shield is ready
        field[:] = self._lut[self.grid]
        paddle_row[:] = 1
        paddle_row[0, self.paddle:self.paddle + self.p["paddle_width"]] = \
            5 if self.shield else 4
        return self.canvas.frame()


class CatcherChaser(PrivilegedPolicy):
    """Plans the paddle's path over every object already falling: when each lands (from
    its row, the fall interval and the tick) and where, a backward pass over (step, paddle
    position) picks the moves that catch the most good objects and dodge the bad ones (a
    life counts more than a point), earlier catches first. It shields when a bad object is
    about to land on it anyway. Reads the state only."""

    LIFE = 3.0  # what a life is worth, in catches
    GAMMA = 0.97

    def act(self, env: gym.Env) -> np.ndarray:
        e: CatcherEnv = env.unwrapped  # type: ignore[assignment]
        p = e.p
        width, rows, cols, fall = p["paddle_width"], e.rows, e.cols, p["fall_interval"]
        positions = cols - width + 1
        ys, xs = np.nonzero(e.grid)
        if len(ys) == 0:
            return action()
        land = (fall - e.tick) + (rows - 1 - ys) * fall  # the step (1 = this one) it lands
        horizon = int(land.max())
        good = self.LIFE + 1.0 if p["miss_costs_life"] else 1.0
        starts = np.arange(positions)
        gain = np.zeros((horizon + 1, positions))
        for k, x, kind in zip(land.tolist(), xs.tolist(), e.grid[ys, xs].tolist(), strict=True):
            covers = (starts <= x) & (x < starts + width)
            gain[k, covers] += good if kind == GOOD else -(self.LIFE + 1.0)
        moves = np.array(sorted({0, -1, 1, -p["dash"], p["dash"]}, key=abs))
        to = np.clip(starts[None, :] + moves[:, None], 0, positions - 1)  # (moves, positions)
        value = np.zeros(positions)
        for k in range(horizon, 1, -1):
            value = (gain[k] + self.GAMMA * value)[to].max(axis=0)
        # argmax takes the first best move: staying, then the shortest
        goal = int(to[np.argmax((gain[1] + self.GAMMA * value)[to[:, e.paddle]]), e.paddle])
        bad_now = land.min() == 1 and any(
            e.grid[y, x] == BAD and goal <= x < goal + width
            for y, x, k in zip(ys.tolist(), xs.tolist(), land.tolist(), strict=True) if k == 1)
        shield = int(bad_now and p["shield_steps"] > 0 and not e.shield and not e.cooldown)
        if goal == e.paddle:
            return action(ARROW_NONE, 0, shield)
        arrow = ARROW_RIGHT if goal > e.paddle else ARROW_LEFT
        dash = int(abs(goal - e.paddle) > 1)
        return action(arrow, dash, shield)


class CatcherFamily(Family):
    """Catcher variants: arena size, paddle width, spawn and fall rates, bad objects, lives,
    dash and shield, goals and rewards (see `sample_params`)."""

    name = NAME

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        return sample_params(rng)

    def make_env(self, params: Mapping[str, Any]) -> CatcherEnv:
        return CatcherEnv(copy.deepcopy(dict(params)))

    def privileged_policy(self, params: Mapping[str, Any]) -> CatcherChaser:
        return CatcherChaser()
