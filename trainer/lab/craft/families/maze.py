"""The maze family: collect the coins in a maze while enemies roam it.

Each episode draws a new maze (``size`` x ``size`` cells, odd; a depth-first maze with a
fraction ``loops`` of its remaining inner walls knocked through, so there is more than one
way round), ``coins`` coins on free cells and ``enemies`` enemies. An enemy moves every
``enemy_interval`` steps: at random, or (with probability ``enemy_chase``) one step along a
shortest path towards the player. Touching an enemy costs ``hit_penalty`` and a life.

Actions, ``MultiDiscrete([5, 2, 2])``: arrow 1 up / 2 down / 3 left / 4 right moves one cell
(into a wall: no move); button A dashes (up to ``dash`` cells that step, stopping at a
wall); button B freezes the enemies for ``freeze_steps`` steps, ``freezes`` times an episode.

Terminated when every coin is collected (``clear_bonus``) or the lives run out; truncated at
``MAX_STEPS``. Rewards: ``coin_reward`` a coin, ``step_penalty`` every step.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from trainer.lab.craft.families.base import (
    ARROW_DOWN,
    ARROW_LEFT,
    ARROW_NONE,
    ARROW_RIGHT,
    ARROW_UP,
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

NAME = "maze"
PARAMS = ("size", "loops", "coins", "enemies", "enemy_interval", "enemy_chase", "lives",
          "dash", "freezes", "freeze_steps", "coin_reward", "clear_bonus", "hit_penalty",
          "step_penalty", "colours")
LIMITS = {"size": (7, 21), "loops": (0.0, 0.5), "coins": (1, 30), "enemies": (0, 4),
          "enemy_interval": (1, 4), "enemy_chase": (0.0, 1.0), "lives": (1, 3), "dash": (1, 3),
          "freezes": (0, 3), "freeze_steps": (0, 30), "coin_reward": (0.1, 2.0),
          "clear_bonus": (0.0, 10.0), "hit_penalty": (0.0, 5.0), "step_penalty": (0.0, 0.05)}
COLOUR_NAMES = ("wall", "floor", "player", "coin", "enemy", "frozen")
MOVES = {ARROW_UP: (-1, 0), ARROW_DOWN: (1, 0), ARROW_LEFT: (0, -1), ARROW_RIGHT: (0, 1)}
WALL, FLOOR = 1, 0


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """One maze variant's parameters, drawn from ``rng`` alone."""
    size = int(rng.choice([7, 9, 11, 13, 15]))
    freezes = int(rng.integers(0, 4))
    enemies = int(rng.integers(0, 4))
    rooms = ((size - 1) // 2) ** 2
    return {
        "size": size,
        "loops": float(np.round(rng.uniform(0.0, 0.4), 3)),
        "coins": int(rng.integers(3, min(30, rooms - enemies - 1) + 1)),
        "enemies": enemies,
        "enemy_interval": int(rng.integers(1, 5)),
        "enemy_chase": float(np.round(rng.uniform(0.0, 0.8), 3)),
        "lives": int(rng.integers(1, 4)),
        "dash": int(rng.integers(1, 4)),
        "freezes": freezes,
        "freeze_steps": int(rng.integers(5, 31)) if freezes else 0,
        "coin_reward": float(np.round(rng.uniform(0.5, 1.5), 3)),
        "clear_bonus": float(np.round(rng.uniform(0.0, 5.0), 3)),
        "hit_penalty": float(np.round(rng.uniform(0.0, 3.0), 3)),
        "step_penalty": float(np.round(rng.uniform(0.0, 0.01), 4)),
        "colours": {"wall": colour(rng, 30, 140), "floor": colour(rng, 0, 40),
                    "player": colour(rng, 150), "coin": colour(rng, 150),
                    "enemy": colour(rng, 120), "frozen": colour(rng, 60, 200)},
    }


def check_variant_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """``params`` checked against the family's ranges (one ValueError line otherwise)."""
    check_known(params, NAME, PARAMS)
    p: dict[str, Any] = {}
    for name in ("size", "coins", "enemies", "enemy_interval", "lives", "dash", "freezes",
                 "freeze_steps"):
        p[name] = param_int(params, NAME, name, *LIMITS[name])
    if p["size"] % 2 == 0:
        raise ValueError(f"{NAME} parameter size = {p['size']}: must be odd (cells and walls "
                         "alternate)")
    for name in ("loops", "enemy_chase", "coin_reward", "clear_bonus", "hit_penalty",
                 "step_penalty"):
        p[name] = param_float(params, NAME, name, *LIMITS[name])
    cells = ((p["size"] - 1) // 2) ** 2
    if p["coins"] + p["enemies"] + 1 > cells:
        raise ValueError(f"{NAME} parameter coins = {p['coins']}: with {p['enemies']} enemies "
                         f"and the player it exceeds the {cells} rooms of a size "
                         f"{p['size']} maze")
    p["colours"] = check_colours(params.get("colours"), NAME, COLOUR_NAMES)
    return p


def carve(size: int, loops: float, rng: np.random.Generator) -> np.ndarray:
    """A ``size`` x ``size`` maze (1 wall, 0 floor): rooms at odd coordinates joined by a
    depth-first spanning tree, then a fraction ``loops`` of the inner walls between two rooms
    removed."""
    grid = np.ones((size, size), dtype=np.int8)
    n = (size - 1) // 2
    seen = np.zeros((n, n), dtype=bool)
    start = (int(rng.integers(n)), int(rng.integers(n)))
    stack = [start]
    seen[start] = True
    grid[2 * start[0] + 1, 2 * start[1] + 1] = FLOOR
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
                   if 0 <= r + dr < n and 0 <= c + dc < n and not seen[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc = options[int(rng.integers(len(options)))]
        seen[nr, nc] = True
        grid[2 * nr + 1, 2 * nc + 1] = FLOOR
        grid[r + nr + 1, c + nc + 1] = FLOOR
        stack.append((nr, nc))
    inner = [(y, x) for y in range(1, size - 1) for x in range(1, size - 1)
             if grid[y, x] == WALL and (y % 2) != (x % 2)]
    for i in rng.permutation(len(inner))[:int(round(loops * len(inner)))]:
        grid[inner[i]] = FLOOR
    return grid


def distances(grid: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Steps from ``start`` to every floor cell (-1: unreachable), by breadth-first search."""
    dist = np.full(grid.shape, -1, dtype=np.int32)
    dist[start] = 0
    queue = deque([start])
    h, w = grid.shape
    while queue:
        y, x = queue.popleft()
        d = dist[y, x] + 1
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            ny, nx = y + dy, x + dx
            if 0 <= ny < h and 0 <= nx < w and grid[ny, nx] == FLOOR and dist[ny, nx] < 0:
                dist[ny, nx] = d
                queue.append((ny, nx))
    return dist


class MazeEnv(CraftEnv):
    """One maze variant (rules and actions: the module docstring).

    State the privileged agent reads: ``grid`` (1 wall, 0 floor), ``coin_map`` (bool),
    ``player`` (row, col), ``enemy_pos`` (list of (row, col)), ``lives``, ``frozen`` (steps
    left), ``freezes_left``, ``tick``."""

    def __init__(self, params: Mapping[str, Any]) -> None:
        p = check_variant_params(params)
        super().__init__(p)
        self.p = p
        n = p["size"]
        self.grid = np.ones((n, n), dtype=np.int8)
        self.coin_map = np.zeros((n, n), dtype=bool)
        self.player = (1, 1)
        self.enemy_pos: list[tuple[int, int]] = []
        self.lives = p["lives"]
        self.frozen = 0
        self.freezes_left = p["freezes"]
        self.tick = 0
        self.collected = 0
        c = p["colours"]
        # palette: 0 border, 1 floor, 2 wall, 3 coin, 4 player, 5 enemy, 6 frozen enemy
        palette = np.array([[0, 0, 0], c["floor"], c["wall"], c["coin"], c["player"],
                            c["enemy"], c["frozen"]], dtype=np.uint8)
        cell = fit_cell(n + 1, n, 84, 84)
        top = (84 - (n + 1) * cell) // 2
        left = (84 - n * cell) // 2
        self.canvas = Canvas(palette, [Region(1, n, top, left, cell),
                                       Region(n, n, top + cell, left, cell)])

    def _new_episode(self) -> None:
        p, rng = self.p, self.np_random
        self.grid = carve(p["size"], p["loops"], rng)
        rooms = np.argwhere(self.grid == FLOOR)
        rooms = rooms[(rooms[:, 0] % 2 == 1) & (rooms[:, 1] % 2 == 1)]
        pick = rng.permutation(len(rooms))[:1 + p["coins"] + p["enemies"]]
        chosen = [tuple(int(v) for v in rooms[i]) for i in pick]
        self.player = chosen[0]
        self.coin_map[:] = False
        for y, x in chosen[1:1 + p["coins"]]:
            self.coin_map[y, x] = True
        self.enemy_pos = chosen[1 + p["coins"]:]
        self.lives = p["lives"]
        self.frozen = 0
        self.freezes_left = p["freezes"]
        self.tick = 0
        self.collected = 0

    def _open(self, y: int, x: int) -> bool:
        n = self.p["size"]
        return 0 <= y < n and 0 <= x < n and self.grid[y, x] == FLOOR

    def _advance(self, arrow: int, a: int, b: int) -> tuple[float, bool]:
        p = self.p
        reward = -p["step_penalty"]
        if b and self.freezes_left and not self.frozen and p["freeze_steps"]:
            self.freezes_left -= 1
            self.frozen = p["freeze_steps"] + 1  # this step's enemy move included
        if arrow in MOVES:
            dy, dx = MOVES[arrow]
            for _ in range(p["dash"] if a else 1):
                y, x = self.player[0] + dy, self.player[1] + dx
                if not self._open(y, x):
                    break
                self.player = (y, x)
                reward += self._collect()
                if self._hit():
                    break
        hit = self._hit()
        if self.frozen:
            self.frozen -= 1
        else:
            self.tick += 1
            if self.tick >= p["enemy_interval"]:
                self.tick = 0
                self._move_enemies()
                hit = hit or self._hit()
        if hit:
            reward -= p["hit_penalty"]
            self.lives -= 1
        if not self.coin_map.any():
            self.won = True
            return reward + p["clear_bonus"], True
        return reward, self.lives <= 0

    def _collect(self) -> float:
        if self.coin_map[self.player]:
            self.coin_map[self.player] = False
            self.collected += 1
            return self.p["coin_reward"]
        return 0.0

    def _hit(self) -> bool:
        return self.player in self.enemy_pos

    def _move_enemies(self) -> None:
        rng = self.np_random
        toward = None
        moved = []
        for y, x in self.enemy_pos:
            options = [(y + dy, x + dx) for dy, dx in MOVES.values() if self._open(y + dy, x + dx)]
            if rng.random() < self.p["enemy_chase"]:
                if toward is None:
                    toward = distances(self.grid, self.player)
                nxt = min(options, key=lambda c: toward[c]) if options else (y, x)
            else:
                nxt = options[int(rng.integers(len(options)))] if options else (y, x)
            moved.append(nxt)
        self.enemy_pos = moved

    def _info(self) -> dict[str, Any]:
        return {"steps": self.steps, "success": self.won, "lives": self.lives,
                "coins": self.collected}

    def _draw(self) -> np.ndarray:
        status, field = self.canvas.views
        status[:] = 0
        status[0, :self.lives] = 4
        status[0, self.p["size"] - self.freezes_left:] = 6
        field[:] = self.grid + 1
        field[self.coin_map] = 3
        field[self.player] = 4
        colour_index = 6 if self.frozen else 5
        for pos in self.enemy_pos:
            field[pos] = colour_index
        return self.canvas.frame()


class MazeRunner(PrivilegedPolicy):
    """Walks a shortest path to the nearest coin that keeps clear of the enemies (their cells
    and the cells next to them count as walls, unless no such path exists), dashing along
    straight stretches, and freezes the enemies when one is next to it. Reads the state only."""

    def act(self, env: gym.Env) -> np.ndarray:
        e: MazeEnv = env.unwrapped  # type: ignore[assignment]
        p = e.p
        py, px = e.player
        near = [abs(y - py) + abs(x - px) for y, x in e.enemy_pos]
        freeze = int(bool(near) and min(near) <= 2 and e.freezes_left > 0 and not e.frozen
                     and p["freeze_steps"] > 0)
        blocked = e.grid.copy()
        if not e.frozen:
            for y, x in e.enemy_pos:
                for dy, dx in ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)):
                    if 0 <= y + dy < blocked.shape[0] and 0 <= x + dx < blocked.shape[1]:
                        blocked[y + dy, x + dx] = WALL
        blocked[py, px] = FLOOR
        path = self._path(blocked, e) or self._path(e.grid, e)
        if not path:
            return action(ARROW_NONE, 0, freeze)
        first = path[0]
        arrow = next(k for k, (dy, dx) in MOVES.items() if (py + dy, px + dx) == first)
        run = 1
        dy, dx = MOVES[arrow]
        while run < len(path) and path[run] == (py + dy * (run + 1), px + dx * (run + 1)) and \
                not e.coin_map[path[run - 1]]:
            run += 1
        dash = int(p["dash"] > 1 and run >= p["dash"])
        return action(arrow, dash, freeze)

    @staticmethod
    def _path(grid: np.ndarray, e: MazeEnv) -> list[tuple[int, int]]:
        """Cells from the player (exclusive) to the nearest coin through floor of ``grid``."""
        start = e.player
        prev: dict[tuple[int, int], tuple[int, int]] = {start: start}
        queue = deque([start])
        h, w = grid.shape
        while queue:
            cell = queue.popleft()
            if e.coin_map[cell] and cell != start:
                path = [cell]
                while prev[path[-1]] != start:
                    path.append(prev[path[-1]])
                return path[::-1]
            y, x = cell
            for dy, dx in MOVES.values():
                nxt = (y + dy, x + dx)
                if 0 <= nxt[0] < h and 0 <= nxt[1] < w and grid[nxt] == FLOOR and \
                        nxt not in prev:
                    prev[nxt] = cell
                    queue.append(nxt)
        return []


class MazeFamily(Family):
    """Maze variants: size and loopiness, coins, enemies and how they hunt, lives, dash and
    freeze, rewards and colours (see `sample_params`)."""

    name = NAME

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        return sample_params(rng)

    def make_env(self, params: Mapping[str, Any]) -> MazeEnv:
        return MazeEnv(copy.deepcopy(dict(params)))

    def privileged_policy(self, params: Mapping[str, Any]) -> MazeRunner:
        return MazeRunner()
