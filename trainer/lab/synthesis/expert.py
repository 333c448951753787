"""A privileged expert for MiniGrid tasks: a planner that reads the full grid.

``Expert`` plans with breadth-first search over (x, y, direction) states on the true grid
(``env.unwrapped.grid``, the agent's position, direction and what it carries) and returns one
MiniGrid action per step. Tasks, by environment class:

- pickup (KeyCorridor, UnlockPickup): fetch the key of the locked door's colour, open the door,
  drop the key where it blocks nothing, pick up the target object;
- reach (DoorKey, FourRooms, Empty): the same key/door logic, then step onto the goal;
- reach a cell (Memory): the cell next to the object that matches the cue.

Two views of the grid (``view``): ``"omniscient"`` plans on every cell; ``"explore"`` plans only
on cells the agent has seen this episode (unseen cells are assumed passable) and, while the
object it needs is unseen, walks to the nearest unseen cell, opening closed doors on the way. The
second expert's choices depend far more on what the agent can see, which makes it the easier
one for a memoryless student on the egocentric view to imitate (measured in docs/graphs.md).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE = 0, 1, 2, 3, 4, 5
DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # MiniGrid's DIR_TO_VEC
VIEWS = ("explore", "omniscient")
# environment class -> task kind
TASKS = {"KeyCorridorEnv": "pickup", "UnlockPickupEnv": "pickup", "DoorKeyEnv": "goal",
         "FourRoomsEnv": "goal", "EmptyEnv": "goal", "MemoryEnv": "cell"}
Pose = tuple[int, int, int]


def task_kind(env: Any) -> str:
    """The task of ``env`` (any wrapper of a MiniGrid env); ValueError when there is no expert."""
    name = type(env.unwrapped).__name__
    if name not in TASKS:
        spec = getattr(env, "spec", None)
        env_id = spec.id if spec is not None else name
        raise ValueError(f"--teacher-from=expert: no expert planner for {env_id!r} ({name}); "
                         f"experts exist for {', '.join(sorted(TASKS))}")
    return TASKS[name]


def check_view(view: str) -> str:
    """ValueError unless ``view`` names an expert view."""
    if view not in VIEWS:
        raise ValueError(f"--expert={view!r}: not one of {', '.join(VIEWS)}")
    return view


class Expert:
    """The planner for one environment instance; ``reset`` per episode, ``observe`` per step."""

    def __init__(self, env: Any, view: str = "explore") -> None:
        self.env = env
        self.kind = task_kind(env)
        self.view = check_view(view)
        self.known = np.zeros((0, 0), bool)

    def play(self, seed: int) -> tuple[bool, int]:
        """Play one episode of ``self.env`` from ``seed`` alone; (succeeded, steps)."""
        obs, _ = self.env.reset(seed=seed)
        self.reset(obs)
        done, total, steps = False, 0.0, 0
        while not done:
            obs, reward, term, trunc, _ = self.env.step(self.act())
            self.observe(obs)
            total, steps, done = total + float(reward), steps + 1, term or trunc
        return total > 0, steps

    # ------------------------------------------------------------ knowledge

    def reset(self, image: np.ndarray) -> None:
        """Start an episode from its first observation image (7, 7, 3)."""
        u = self.env.unwrapped
        self.known = np.full((u.width, u.height), self.view == "omniscient")
        self.observe(image)

    def observe(self, image: np.ndarray) -> None:
        """Mark the cells the observation shows (non-"unseen" codes) as known."""
        if self.view == "omniscient":
            return
        u = self.env.unwrapped
        x0, y0, x1, y1 = u.get_view_exts()
        for x in range(max(x0, 0), min(x1, u.width)):
            for y in range(max(y0, 0), min(y1, u.height)):
                rel = u.relative_coords(x, y)
                if rel is not None and image[rel[0], rel[1], 0] != 0:
                    self.known[x, y] = True

    # ------------------------------------------------------------ grid queries

    def _cell(self, x: int, y: int) -> Any:
        return self.env.unwrapped.grid.get(x, y)

    def _passable(self, carrying: Any, blocked: tuple[int, int] | None = None
                  ) -> Callable[[int, int], bool]:
        u = self.env.unwrapped

        def ok(x: int, y: int) -> bool:
            if not (0 <= x < u.width and 0 <= y < u.height) or (x, y) == blocked:
                return False
            if not self.known[x, y]:
                return True
            c = u.grid.get(x, y)
            if c is None or c.type in ("floor", "goal"):
                return True
            if c.type == "door":
                return (c.is_open or not c.is_locked
                        or (carrying is not None and carrying.type == "key"
                            and carrying.color == c.color))
            return False
        return ok

    def _find(self, pred: Callable[[Any], bool]) -> list[tuple[int, int]]:
        u = self.env.unwrapped
        return [(x, y) for x in range(u.width) for y in range(u.height)
                if self.known[x, y] and (c := u.grid.get(x, y)) is not None and pred(c)]

    def _pose(self) -> Pose:
        u = self.env.unwrapped
        return int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir)

    # ------------------------------------------------------------ search

    @staticmethod
    def _search(start: Pose, passable: Callable[[int, int], bool],
                done: Callable[[Pose], bool]) -> list[int] | None:
        """Shortest action list (left/right/forward) from ``start`` to a pose with ``done``."""
        if done(start):
            return []
        parent: dict[Pose, tuple[Pose, int]] = {start: (start, -1)}
        queue = deque([start])
        while queue:
            pose = queue.popleft()
            x, y, d = pose
            dx, dy = DIRS[d]
            steps = [(LEFT, (x, y, (d - 1) % 4)), (RIGHT, (x, y, (d + 1) % 4))]
            if passable(x + dx, y + dy):
                steps.insert(0, (FORWARD, (x + dx, y + dy, d)))
            for action, nxt in steps:
                if nxt in parent:
                    continue
                parent[nxt] = (pose, action)
                if done(nxt):
                    path = []
                    while nxt != start:
                        nxt, a = parent[nxt]
                        path.append(a)
                    return path[::-1]
                queue.append(nxt)
        return None

    @staticmethod
    def _facing(cells: list[tuple[int, int]]) -> Callable[[Pose], bool]:
        targets = set(cells)
        return lambda p: (p[0] + DIRS[p[2]][0], p[1] + DIRS[p[2]][1]) in targets

    @staticmethod
    def _on(cells: list[tuple[int, int]]) -> Callable[[Pose], bool]:
        targets = set(cells)
        return lambda p: (p[0], p[1]) in targets

    def _step(self, path: list[int]) -> int:
        """The path's first action, a toggle where it walks into a closed door."""
        if path[0] == FORWARD:
            u = self.env.unwrapped
            fx, fy = u.front_pos
            c = u.grid.get(int(fx), int(fy))
            if c is not None and c.type == "door" and not c.is_open:
                return TOGGLE
        return path[0]

    # ------------------------------------------------------------ policy

    def _targets(self) -> tuple[list[tuple[int, int]], Callable[[list], Callable[[Pose], bool]]]:
        u = self.env.unwrapped
        if self.kind == "pickup":
            pos = u.obj.cur_pos
            known = pos is not None and self.known[pos[0], pos[1]]
            return ([(int(pos[0]), int(pos[1]))] if known else []), self._facing
        if self.kind == "goal":
            return self._find(lambda c: c.type == "goal"), self._on
        return [tuple(int(v) for v in u.success_pos)], self._on

    def act(self) -> int:
        """The expert's action in the environment's current state."""
        u = self.env.unwrapped
        pose, carrying = self._pose(), u.carrying
        targets, goal_of = self._targets()
        holding_key = carrying is not None and carrying.type == "key"
        if targets:
            if self.kind == "pickup" and carrying is not None:
                action = self._drop_or_walk(pose, targets)
                if action is not None:
                    return action
            else:
                path = self._search(pose, self._passable(carrying), goal_of(targets))
                if path is not None:
                    return PICKUP if not path else self._step(path)
        locked = self._find(lambda c: c.type == "door" and c.is_locked)
        if holding_key:
            doors = [p for p in locked if self._cell(*p).color == carrying.color]
            path = self._search(pose, self._passable(carrying), self._facing(doors))
            if doors and path is not None:
                return TOGGLE if not path else self._step(path)
        elif carrying is None:
            colours = {self._cell(*p).color for p in locked}
            keys = self._find(lambda c: c.type == "key"
                              and (not colours or c.color in colours))
            path = self._search(pose, self._passable(None), self._facing(keys))
            if keys and path is not None:
                return PICKUP if not path else self._step(path)
        return self._explore(pose, carrying)

    def _drop_or_walk(self, pose: Pose, targets: list[tuple[int, int]]) -> int | None:
        """Carrying something but the task is a pickup: walk to the nearest pose whose front
        cell is empty and can be blocked without cutting the target off, and drop it there;
        None while the target is unreachable without what it carries (the key)."""
        u = self.env.unwrapped
        done = self._facing(targets)
        if self._search(pose, self._passable(None), done) is None:
            return None
        free = self._passable(None)

        def drop_spot(p: Pose) -> bool:
            fx, fy = p[0] + DIRS[p[2]][0], p[1] + DIRS[p[2]][1]
            if not (0 <= fx < u.width and 0 <= fy < u.height) or (fx, fy) in targets:
                return False
            if not self.known[fx, fy] or u.grid.get(fx, fy) is not None:
                return False
            return self._search(p, self._passable(None, (fx, fy)), done) is not None

        path = self._search(pose, free, drop_spot)
        if path is None:
            return None
        return DROP if not path else self._step(path)

    def _explore(self, pose: Pose, carrying: Any) -> int:
        """Walk to the nearest unseen cell; with nothing unseen left, plan on the true grid."""
        unseen = lambda p: not self.known[p[0], p[1]]  # noqa: E731
        path = self._search(pose, self._passable(carrying), unseen)
        if path:
            return self._step(path)
        if not self.known.all():
            self.known[:] = True
            return self.act()
        return FORWARD
