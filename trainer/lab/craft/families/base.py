"""What the procedural families share: the fixed-interface environment base, action and
parameter checks, and a cell-grid renderer that draws an 84x84x3 frame in a few microseconds.

A family's environment subclasses `CraftEnv` and provides ``_new_episode()`` (called by
``reset`` after the seed is applied; all randomness from ``self.np_random``),
``_advance(arrow, a, b) -> (reward, terminated)`` (one step of its dynamics) and
``_draw() -> frame`` (the observation of the current state).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from trainer.lab.craft.interface import ACTION_NVEC, MAX_STEPS, OBSERVATION_SHAPE

ARROW_NONE, ARROW_UP, ARROW_DOWN, ARROW_LEFT, ARROW_RIGHT = range(5)
ACTION_FIELDS = ("arrow", "button_a", "button_b")
FRAME_H, FRAME_W = OBSERVATION_SHAPE[:2]


def check_action(action: object) -> tuple[int, int, int]:
    """``action`` as (arrow, a, b); ValueError naming the field, value and range otherwise."""
    arr = np.asarray(action)
    if arr.shape != (len(ACTION_NVEC),):
        raise ValueError(f"action has shape {arr.shape}, expected ({len(ACTION_NVEC)},)")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"action = {arr.tolist()} is not integer-valued")
    out = []
    for name, v, n in zip(ACTION_FIELDS, arr.tolist(), ACTION_NVEC, strict=True):
        if not 0 <= v < n:
            raise ValueError(f"action {name} = {v}: out of range 0..{n - 1}")
        out.append(int(v))
    return out[0], out[1], out[2]


def action(arrow: int = ARROW_NONE, a: int = 0, b: int = 0) -> np.ndarray:
    """The MultiDiscrete action (arrow, a, b) as the interface's int64 array."""
    return np.array([arrow, a, b], dtype=np.int64)


# ------------------------------------------------------------------------------ parameters


def param_int(params: Mapping[str, Any], family: str, name: str, low: int, high: int) -> int:
    """``params[name]`` as an int in ``low..high``; one ValueError line otherwise."""
    v = _get(params, family, name)
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise ValueError(f"{family} parameter {name} = {v!r}: expected an integer "
                         f"{low}..{high}")
    if not low <= int(v) <= high:
        raise ValueError(f"{family} parameter {name} = {v}: out of range {low}..{high}")
    return int(v)


def param_float(params: Mapping[str, Any], family: str, name: str, low: float,
                high: float) -> float:
    """``params[name]`` as a finite float in ``low..high``; one ValueError line otherwise."""
    v = _get(params, family, name)
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise ValueError(f"{family} parameter {name} = {v!r}: expected a number "
                         f"{low}..{high}")
    if not (np.isfinite(v) and low <= float(v) <= high):
        raise ValueError(f"{family} parameter {name} = {v}: out of range {low}..{high}")
    return float(v)


def param_choice(params: Mapping[str, Any], family: str, name: str,
                 choices: Sequence[str]) -> str:
    """``params[name]``, one of ``choices``; one ValueError line otherwise."""
    v = _get(params, family, name)
    if v not in choices:
        raise ValueError(f"{family} parameter {name} = {v!r}: must be one of "
                         f"{', '.join(choices)}")
    return str(v)


def check_known(params: Mapping[str, Any], family: str, known: Sequence[str]) -> None:
    """Refuse a parameter the family does not have (a typo would otherwise pass unseen) and
    a missing one."""
    if not isinstance(params, Mapping):
        raise ValueError(f"{family} parameters: expected a mapping, got {type(params).__name__}")
    extra = sorted(set(params) - set(known))
    if extra:
        raise ValueError(f"{family} parameter {extra[0]!r} is unknown; the parameters are "
                         f"{', '.join(known)}")
    for name in known:
        _get(params, family, name)


def check_colours(value: Any, family: str, names: tuple[str, ...]) -> dict[str, list[int]]:
    """A ``{name: [r, g, b]}`` table with exactly ``names``; one ValueError line otherwise."""
    if not isinstance(value, Mapping) or set(value) != set(names):
        raise ValueError(f"{family} parameter colours = {value!r}: expected a table of "
                         f"{', '.join(names)}")
    for name, rgb in value.items():
        if not (isinstance(rgb, list | tuple) and len(rgb) == 3 and all(
                isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in rgb)):
            raise ValueError(f"{family} parameter colours.{name} = {rgb!r}: expected [r, g, b], "
                             "each 0..255")
    return {name: list(value[name]) for name in names}


def _get(params: Mapping[str, Any], family: str, name: str) -> Any:
    if name not in params:
        raise ValueError(f"{family} parameter {name} is missing")
    return params[name]


def colour(rng: np.random.Generator, low: int = 60, high: int = 256) -> list[int]:
    """A random RGB colour, each channel in ``low..high-1``."""
    return [int(c) for c in rng.integers(low, high, size=3)]


# ------------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class Region:
    """A ``rows`` x ``cols`` grid of square cells of ``cell`` pixels at pixel (``top``,
    ``left``) of the frame; ``gap`` pixels of each cell's right and bottom edge show the
    background, drawing a grid."""

    rows: int
    cols: int
    top: int
    left: int
    cell: int
    gap: int = 0


class Canvas:
    """Draws cell grids into one 84x84x3 frame: write palette indices into ``views[i]`` (one
    per `Region`), then `frame` gathers the pixels through a precomputed map, so a frame costs
    two numpy gathers whatever is on it."""

    def __init__(self, palette: np.ndarray, regions: Sequence[Region], background: int = 0):
        self.palette = np.ascontiguousarray(palette, dtype=np.uint8)
        if self.palette.ndim != 2 or self.palette.shape[1] != 3:
            raise ValueError(f"palette has shape {self.palette.shape}, expected (n, 3)")
        sizes = [r.rows * r.cols for r in regions]
        self._plane = np.full(1 + sum(sizes), background, dtype=np.intp)  # slot 0: background
        pixel_map = np.zeros((FRAME_H, FRAME_W), dtype=np.intp)
        self.views: list[np.ndarray] = []
        start = 1
        for r, size in zip(regions, sizes, strict=True):
            if r.top < 0 or r.left < 0 or r.top + r.rows * r.cell > FRAME_H or \
                    r.left + r.cols * r.cell > FRAME_W:
                raise ValueError(f"region {r} does not fit in {FRAME_H}x{FRAME_W}")
            self.views.append(self._plane[start:start + size].reshape(r.rows, r.cols))
            inner = np.arange(r.cell) < r.cell - r.gap
            for i in range(r.rows):
                for j in range(r.cols):
                    y, x = r.top + i * r.cell, r.left + j * r.cell
                    block = pixel_map[y:y + r.cell, x:x + r.cell]
                    block[np.ix_(inner, inner)] = start + i * r.cols + j
            start += size
        self._map = pixel_map.ravel()

    def frame(self) -> np.ndarray:
        """The frame for what the views hold now (a new array)."""
        return np.take(self.palette, np.take(self._plane, self._map), axis=0).reshape(
            OBSERVATION_SHAPE)


def fit_cell(rows: int, cols: int, height: int, width: int) -> int:
    """The largest square cell size that fits ``rows`` x ``cols`` cells into the box."""
    return max(1, min(height // rows, width // cols))


# --------------------------------------------------------------------------- environment


class CraftEnv(gym.Env):
    """The fixed interface (`trainer.lab.craft.interface`) over a family's dynamics: 84x84x3
    uint8 frames, MultiDiscrete([5, 2, 2]) actions, truncation at MAX_STEPS, deterministic
    under ``reset(seed=...)``. ``episode`` counts resets and ``steps`` the current episode's
    steps; both are read by the privileged agents. A family sets ``won`` when an episode
    ends by reaching its goal; ``info["success"]`` reports it."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, params: Mapping[str, Any]) -> None:
        self.params = dict(params)
        self.observation_space = gym.spaces.Box(0, 255, OBSERVATION_SHAPE, np.uint8)
        self.action_space = gym.spaces.MultiDiscrete(ACTION_NVEC)
        self.render_mode = "rgb_array"
        self.episode = 0
        self.steps = 0
        self.won = False
        self._frame: np.ndarray | None = None
        self._over = False
        self._ended = (False, False)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episode += 1
        self.steps = 0
        self.won = False
        self._over = False
        self._ended = (False, False)
        self._new_episode()
        self._frame = self._draw()
        return self._frame, self._info()

    def step(self, action: object) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._frame is None:
            raise RuntimeError("step() before reset(): call reset() first")
        arrow, a, b = check_action(action)
        if self._over:  # past the end: nothing moves until reset()
            return self._frame, 0.0, self._ended[0], self._ended[1], self._info()
        self.steps += 1
        reward, terminated = self._advance(arrow, a, b)
        truncated = not terminated and self.steps >= MAX_STEPS
        self._over = terminated or truncated
        self._ended = (bool(terminated), bool(truncated))
        self._frame = self._draw()
        return self._frame, float(reward), bool(terminated), bool(truncated), self._info()

    def render(self) -> np.ndarray:
        if self._frame is None:
            raise RuntimeError("render() before reset(): call reset() first")
        return self._frame.copy()

    def _info(self) -> dict[str, Any]:
        return {"steps": self.steps, "success": self.won}
