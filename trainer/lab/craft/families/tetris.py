"""The Tetris family: variants of tetris-gymnasium's engine behind the fixed interface.

Built on `tetris_gymnasium` 0.3.1 (`tetris_gymnasium.envs.tetris.Tetris`, Farama's
configurable Tetris): its board, pieces, collision, rotation, line clearing, piece queue,
randomizers and holder are the game. Its ``step`` is not used (one MultiDiscrete action can
press several of its actions at once, and its observation builder deep-copies pieces every
step), and its ``render`` is not either (it fails under numpy 2.4 and is not 84x84): this
module renders the board, the active piece (brighter), the queue preview and the held piece.

Actions, ``MultiDiscrete([5, 2, 2])``, applied in this order within a step:

- button B: hold (swap with the held piece, once per piece) when the variant has ``hold``,
  otherwise rotate counter-clockwise;
- button A: rotate clockwise (if the rotated piece fits where it is);
- arrow: 0 none, 1 up = hard drop (lock at once), 2 down = soft drop one row, 3 left,
  4 right (one column, if it fits);
- gravity: every ``interval`` steps the piece falls a row, or locks if it cannot. The
  interval starts at ``gravity_interval`` and falls by one every ``speedup_every`` locked
  pieces (0: never) down to ``gravity_min``.

Terminated when a new piece cannot spawn (top-out), when the stack reaches ``topout_rows``
rows (0: no such rule) or after ``lines_goal`` cleared lines (0: no goal); truncated at
``MAX_STEPS``. Reward: ``line_rewards[n]`` for clearing n lines at once, ``piece_reward``
per locked piece, ``survival_reward`` per step and ``game_over_reward`` on a top-out.

The piece order comes from the engine's randomizer, whose generator is reseeded from the
environment's ``np_random`` on every reset, so ``reset(seed=s)`` fixes the whole episode
(the engine's own seeding ignores seed 0 and draws from the OS otherwise).
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from tetris_gymnasium.components.tetromino import Tetromino
from tetris_gymnasium.components.tetromino_queue import TetrominoQueue
from tetris_gymnasium.components.tetromino_randomizer import BagRandomizer, TrueRandomizer
from tetris_gymnasium.envs.tetris import Tetris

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
    check_known,
    colour,
    fit_cell,
    param_choice,
    param_float,
    param_int,
)
from trainer.lab.craft.interface import Family, PrivilegedPolicy

NAME = "tetris"
_STANDARD = {t.id: t for t in Tetris.TETROMINOES}
#: name -> (matrix, colour). The seven tetrominoes are the engine's; the rest are extra shapes.
PIECES: dict[str, tuple[np.ndarray, list[int]]] = {
    **{name: (_STANDARD[i].matrix, list(_STANDARD[i].color_rgb))
       for i, name in enumerate("IOTSZJL")},
    "mono": (np.array([[1]], np.uint8), [200, 200, 200]),
    "domino": (np.array([[1, 1], [0, 0]], np.uint8), [240, 120, 200]),
    "I3": (np.array([[0, 0, 0], [1, 1, 1], [0, 0, 0]], np.uint8), [120, 200, 255]),
    "V3": (np.array([[1, 0], [1, 1]], np.uint8), [255, 200, 120]),
    "plus": (np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8), [200, 255, 120]),
    "U": (np.array([[1, 0, 1], [1, 1, 1], [0, 0, 0]], np.uint8), [160, 120, 255]),
}
TETROMINOES = tuple("IOTSZJL")
EXTRAS = ("mono", "domino", "I3", "V3", "plus", "U")
RANDOMIZERS = ("bag", "uniform")
PARAMS = ("width", "height", "pieces", "randomizer", "preview", "hold", "gravity_interval",
          "gravity_min", "speedup_every", "lines_goal", "topout_rows", "line_rewards",
          "piece_reward", "survival_reward", "game_over_reward", "background")
LIMITS = {"width": (6, 12), "height": (12, 22), "preview": (1, 4), "gravity_interval": (1, 6),
          "speedup_every": (0, 50), "lines_goal": (0, 100), "line_reward": (0.0, 10.0),
          "piece_reward": (0.0, 1.0), "survival_reward": (0.0, 0.1),
          "game_over_reward": (-10.0, 0.0)}
MAX_CLEAR = 4  # the tallest piece is 4 rows: at most 4 lines clear at once
PREVIEW_CELL = 3


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """One Tetris variant's parameters, drawn from ``rng`` alone."""
    width = int(rng.integers(6, 13))
    height = int(rng.integers(12, 23))
    if rng.random() < 0.4:
        pieces = list(TETROMINOES)
    else:
        k = int(rng.integers(3, 7))
        pieces = [TETROMINOES[i] for i in sorted(rng.choice(7, size=k, replace=False))]
    if rng.random() < 0.35:
        k = int(rng.integers(1, 3))
        pieces += [EXTRAS[i] for i in sorted(rng.choice(len(EXTRAS), size=k, replace=False))]
    interval = int(rng.integers(1, 7))
    base = float(np.round(rng.uniform(0.5, 2.0), 3))
    growth = float(rng.uniform(1.0, 2.0))
    return {
        "width": width,
        "height": height,
        "pieces": pieces,
        "randomizer": RANDOMIZERS[int(rng.integers(2))],
        "preview": int(rng.integers(1, 5)),
        "hold": bool(rng.random() < 0.5),
        "gravity_interval": interval,
        "gravity_min": int(rng.integers(1, interval + 1)),
        "speedup_every": 0 if rng.random() < 0.4 else int(rng.integers(5, 31)),
        "lines_goal": 0 if rng.random() < 0.8 else int(rng.integers(40, 101)),
        "topout_rows": 0 if rng.random() < 0.6 else int(rng.integers(height - 6, height)),
        "line_rewards": [0.0] + [float(np.round(min(base * n ** growth, 10.0), 3))
                                 for n in range(1, MAX_CLEAR + 1)],
        "piece_reward": float(np.round(rng.uniform(0.0, 0.2), 3)) if rng.random() < 0.5 else 0.0,
        "survival_reward": float(np.round(rng.uniform(0.0, 0.02), 4))
        if rng.random() < 0.5 else 0.0,
        "game_over_reward": float(np.round(rng.uniform(-5.0, 0.0), 3)),
        "background": colour(rng, 0, 60),
    }


def check_variant_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """``params`` checked against the family's ranges; one ValueError line naming the
    parameter, its value and the limit otherwise."""
    check_known(params, NAME, PARAMS)
    p: dict[str, Any] = {}
    for name in ("width", "height", "preview", "gravity_interval", "speedup_every",
                 "lines_goal"):
        p[name] = param_int(params, NAME, name, *LIMITS[name])
    p["gravity_min"] = param_int(params, NAME, "gravity_min", 1, p["gravity_interval"])
    p["topout_rows"] = param_int(params, NAME, "topout_rows", 0, p["height"])
    p["randomizer"] = param_choice(params, NAME, "randomizer", RANDOMIZERS)
    if not isinstance(params.get("hold"), bool):
        raise ValueError(f"{NAME} parameter hold = {params.get('hold')!r}: expected true/false")
    p["hold"] = params["hold"]
    pieces = params.get("pieces")
    if not isinstance(pieces, list | tuple) or not 1 <= len(pieces) <= len(PIECES):
        raise ValueError(f"{NAME} parameter pieces = {pieces!r}: expected a list of 1.."
                         f"{len(PIECES)} piece names")
    for name in pieces:
        if not isinstance(name, str) or name not in PIECES:
            raise ValueError(f"{NAME} parameter pieces: {name!r} is not a piece; pieces are "
                             f"{', '.join(PIECES)}")
    if len(set(pieces)) != len(pieces):
        raise ValueError(f"{NAME} parameter pieces = {list(pieces)}: a piece appears twice")
    p["pieces"] = list(pieces)
    lr = params.get("line_rewards")
    if not isinstance(lr, list | tuple) or len(lr) != MAX_CLEAR + 1:
        raise ValueError(f"{NAME} parameter line_rewards = {lr!r}: expected {MAX_CLEAR + 1} "
                         "numbers (reward for clearing 0..4 lines at once)")
    p["line_rewards"] = [_line_reward(i, v) for i, v in enumerate(lr)]
    for name in ("piece_reward", "survival_reward", "game_over_reward"):
        p[name] = param_float(params, NAME, name, *LIMITS[name])
    bg = params.get("background")
    if not (isinstance(bg, list | tuple) and len(bg) == 3 and all(
            isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in bg)):
        raise ValueError(f"{NAME} parameter background = {bg!r}: expected [r, g, b], each 0..255")
    p["background"] = list(bg)
    return p


def _line_reward(i: int, v: Any) -> float:
    return param_float({f"line_rewards[{i}]": v}, NAME, f"line_rewards[{i}]",
                       *LIMITS["line_reward"])


class TetrisEnv(CraftEnv):
    """One Tetris variant (see the module docstring for the rules and the action mapping).

    State the privileged agent reads: ``game`` (the engine: ``board``, ``active_tetromino``,
    ``x``, ``y``, ``queue``, ``holder``, ``has_swapped``), ``width``, ``height``, ``pad``
    (the engine's board padding) and ``piece_serial`` (changes whenever a new piece is
    active)."""

    def __init__(self, params: Mapping[str, Any]) -> None:
        p = check_variant_params(params)
        super().__init__(p)
        self.p = p
        self.width, self.height = p["width"], p["height"]
        shapes = [Tetromino(i, list(PIECES[n][1]), PIECES[n][0].copy())
                  for i, n in enumerate(p["pieces"])]
        game = Tetris(width=self.width, height=self.height, gravity=False, tetrominoes=shapes)
        # The engine's constructor ignores a randomizer or queue passed in (it only builds its
        # defaults): the variant's are set here, before the first reset.
        n = len(shapes)
        game.randomizer = BagRandomizer(n) if p["randomizer"] == "bag" else TrueRandomizer(n)
        game.queue = TetrominoQueue(game.randomizer, size=p["preview"])
        self.game = game
        self.pad = game.padding
        self.n_pieces = n
        self.piece_serial = 0
        self.pieces_locked = 0
        self.lines = 0
        self._tick = 0
        self._build_canvas()

    # -- dynamics ------------------------------------------------------------------------

    @property
    def gravity_interval(self) -> int:
        """Steps per row the piece falls now."""
        p = self.p
        faster = self.pieces_locked // p["speedup_every"] if p["speedup_every"] else 0
        return max(p["gravity_min"], p["gravity_interval"] - faster)

    def stack_height(self) -> int:
        """Rows from the floor to the highest locked cell."""
        filled = np.flatnonzero(self.game.board[:self.height, self.pad:self.pad + self.width]
                                .any(axis=1))
        return 0 if filled.size == 0 else self.height - int(filled[0])

    def _new_episode(self) -> None:
        g = self.game
        seed = int(self.np_random.integers(2 ** 63))
        g.randomizer.rng = np.random.Generator(np.random.PCG64(seed))
        g.reset(seed=None)  # keeps the generator set above; refills the queue from it
        self.piece_serial += 1
        self.pieces_locked = 0
        self.lines = 0
        self._tick = 0

    def _advance(self, arrow: int, a: int, b: int) -> tuple[float, bool]:
        g = self.game
        p = self.p
        reward = p["survival_reward"]
        if b:
            if p["hold"]:
                self._hold()
            else:
                self._rotate(clockwise=False)
        if a:
            self._rotate(clockwise=True)
        locked: tuple[float, bool] | None = None
        if arrow == ARROW_LEFT and not g.collision(g.active_tetromino, g.x - 1, g.y):
            g.x -= 1
        elif arrow == ARROW_RIGHT and not g.collision(g.active_tetromino, g.x + 1, g.y):
            g.x += 1
        elif arrow == ARROW_DOWN and not g.collision(g.active_tetromino, g.x, g.y + 1):
            g.y += 1
        elif arrow == ARROW_UP:
            locked = self._lock()
        if locked is None:
            self._tick += 1
            if self._tick >= self.gravity_interval:
                self._tick = 0
                if g.collision(g.active_tetromino, g.x, g.y + 1):
                    locked = self._lock()
                else:
                    g.y += 1
        if locked is None:
            return reward, False
        return reward + locked[0], locked[1]

    def _rotate(self, clockwise: bool) -> None:
        g = self.game
        turned = g.rotate(g.active_tetromino, clockwise)
        if not g.collision(turned, g.x, g.y):
            g.active_tetromino = turned

    def _hold(self) -> None:
        g = self.game
        if g.has_swapped:
            return
        # the engine's swap (Tetris.step's ``swap`` branch), without its observation build
        g.active_tetromino = g.holder.swap(g.active_tetromino)
        g.has_swapped = True
        if g.active_tetromino is None:
            g.spawn_tetromino()
        else:
            g.reset_tetromino_position()
        self.piece_serial += 1

    def _lock(self) -> tuple[float, bool]:
        """Lock the piece (the engine drops it first), spawn the next; (reward, terminated)."""
        g = self.game
        p = self.p
        _, game_over, lines = g.commit_active_tetromino()
        self._tick = 0
        self.piece_serial += 1
        if game_over:
            return p["game_over_reward"], True
        lines = int(lines)
        self.pieces_locked += 1
        self.lines += lines
        reward = p["line_rewards"][min(lines, MAX_CLEAR)] + p["piece_reward"]
        if p["topout_rows"] and self.stack_height() >= p["topout_rows"]:
            return reward + p["game_over_reward"], True
        if p["lines_goal"] and self.lines >= p["lines_goal"]:
            self.won = True
            return reward, True
        return reward, False

    def _info(self) -> dict[str, Any]:
        return {"steps": self.steps, "success": self.won, "lines": self.lines,
                "pieces": self.pieces_locked}

    # -- rendering -----------------------------------------------------------------------

    def _build_canvas(self) -> None:
        n, pad, p = self.n_pieces, self.pad, self.p
        side = pad * PREVIEW_CELL
        board_w = 84 - side - 4
        cell = fit_cell(self.height, self.width, 84, board_w)
        top = (84 - self.height * cell) // 2
        regions = [Region(self.height, self.width, top, 1, cell, gap=1 if cell >= 4 else 0)]
        boxes = p["preview"] + (1 if p["hold"] else 0)
        step = min(side + 2, 84 // boxes)
        regions += [Region(pad, pad, 1 + k * step, 84 - side - 1, PREVIEW_CELL)
                    for k in range(boxes)]
        # palette: 0 background, 1 empty cell, 2.. locked pieces (the engine's board values),
        # then the active piece's brighter colours
        colours = [PIECES[name][1] for name in p["pieces"]]
        bright = [[min(255, c + 60) for c in rgb] for rgb in colours]
        empty = [min(255, c + 25) for c in p["background"]]
        palette = np.array([p["background"], empty, *colours, *bright], dtype=np.uint8)
        self.canvas = Canvas(palette, regions)
        self._board_lut = np.arange(2 + n, dtype=np.intp)
        self._board_lut[0] = 1
        self._active_offset = n  # board value v (2..) -> active colour v + n

    def _draw(self) -> np.ndarray:
        g, pad, h, w = self.game, self.pad, self.height, self.width
        views = self.canvas.views
        board = views[0]
        board[:] = self._board_lut[g.board[:h, pad:pad + w]]
        t = g.active_tetromino
        if t is not None:
            m = t.matrix
            ys, xs = np.nonzero(m)
            ys, xs = ys + g.y, xs + g.x - pad
            inside = (ys < h) & (xs >= 0) & (xs < w)
            board[ys[inside], xs[inside]] = m[m > 0][inside].astype(np.intp) + \
                self._active_offset
        shown = [self.game.tetrominoes[i].matrix for i in g.queue.get_queue()]
        if self.p["hold"]:
            held = g.holder.get_tetrominoes()
            shown.append(held[0].matrix if held else None)
        for view, m in zip(views[1:], shown, strict=True):
            view[:] = 1
            if m is not None:
                view[:m.shape[0], :m.shape[1]] = np.where(m > 0, m, 1)
        return self.canvas.frame()


# ------------------------------------------------------------------------ privileged agent

# Board evaluation weights (aggregate height, complete lines, holes, bumpiness): the
# well-known hand-tuned linear evaluator for one-piece placement search (Yiyuan Lee, 2013).
WEIGHTS = (-0.510066, 0.760666, -0.35663, -0.184483)


def board_features(occupied: np.ndarray) -> tuple[float, int, int, float]:
    """(aggregate height, lines that would clear, holes, bumpiness) of a boolean board whose
    row 0 is the top; height and bumpiness are taken after the lines clear (holes never sit in
    a full row)."""
    rows, cols = occupied.shape
    lines = int(occupied.all(axis=1).sum())
    tops = np.where(occupied.any(axis=0), occupied.argmax(axis=0), rows)
    heights = rows - tops
    holes = int(heights.sum() - occupied.sum())
    return (float(heights.sum() - lines * cols), lines, holes,
            float(np.abs(np.diff(heights)).sum()))


@functools.lru_cache(maxsize=256)
def _piece_stats(cells: bytes, shape: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Of a piece's cell mask: its cell rows, its columns, each column's lowest and highest
    cell and the empty cells between them, and (row, cells in it) for each of its rows."""
    mask = np.frombuffer(cells, dtype=bool).reshape(shape)
    ys, xs = np.nonzero(mask)
    pcols = np.unique(xs)
    low = np.array([ys[xs == j].max() for j in pcols])
    high = np.array([ys[xs == j].min() for j in pcols])
    inner_gaps = np.array(int(((low - high + 1) - np.array([(xs == j).sum()
                                                              for j in pcols])).sum()))
    rows = np.unique(ys)
    first_cell = np.array([np.flatnonzero(ys == r)[0] for r in rows])
    per_row = np.array([(ys == r).sum() for r in rows])
    return ys, pcols, low, high, inner_gaps, first_cell, per_row


def board_stats(occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(column tops, the row 0 = top index of each column's highest cell or the row count
    where empty; cells per row; holes) of a boolean board."""
    rows = occupied.shape[0]
    tops = np.where(occupied.any(axis=0), occupied.argmax(axis=0), rows)
    row_counts = occupied.sum(axis=1)
    return tops, row_counts, int((rows - tops).sum() - row_counts.sum())


def placement_scores(occupied: np.ndarray, matrix: np.ndarray, cols: np.ndarray,
                     weights: np.ndarray,
                     stats: tuple[np.ndarray, np.ndarray, int] | None = None) -> np.ndarray:
    """The evaluator's score for dropping ``matrix`` straight down with its left edge at each
    board column in ``cols`` (all in one pass; -inf where it would not fit): the
    `board_features` of each resulting board, weighted, computed from the column tops and row
    counts (``stats``, `board_stats` of ``occupied``) rather than by building the boards."""
    rows, width = occupied.shape
    tops, row_counts, old_holes = stats if stats is not None else board_stats(occupied)
    mask = np.ascontiguousarray(matrix > 0)
    ys, pcols, low, high, inner_gaps, first_cell, per_row = _piece_stats(mask.tobytes(),
                                                                         mask.shape)
    board_cols = cols[:, None] + pcols[None, :]  # (n, piece columns)
    fits = (board_cols[:, 0] >= 0) & (board_cols[:, -1] < width)
    board_cols = np.clip(board_cols, 0, width - 1)
    col_tops = tops[board_cols]
    drop = (col_tops - 1 - low).min(axis=1)  # (n,)
    fits &= drop + ys.min() >= 0
    # holes: the gaps left under each piece column, and inside it
    holes = old_holes + (col_tops - (drop[:, None] + low) - 1).sum(axis=1) + inner_gaps
    new_tops = np.repeat(tops[None, :], len(cols), axis=0)
    np.put_along_axis(new_tops, board_cols, drop[:, None] + high, axis=1)
    new_heights = rows - new_tops
    # lines: rows the piece fills up
    landed_rows = np.clip(ys[first_cell][None, :] + drop[:, None], 0, rows - 1)  # (n, rows)
    lines = (row_counts[landed_rows] + per_row == width).sum(axis=1)
    agg = new_heights.sum(axis=1) - lines * width
    bump = np.abs(np.diff(new_heights, axis=1)).sum(axis=1)
    score = weights[0] * agg + weights[1] * lines + weights[2] * holes + weights[3] * bump
    return np.where(fits, score, -np.inf)


def free_columns(board: np.ndarray, mask: np.ndarray, y: int) -> np.ndarray:
    """For every left edge x of the padded engine ``board``, whether the piece ``mask`` at
    row ``y`` overlaps nothing (the engine's ``collision``, for all x at once)."""
    h, w = mask.shape
    band = board[y:y + h]
    if band.shape[0] < h:  # below the floor padding: nowhere fits
        return np.zeros(board.shape[1] - w + 1, dtype=bool)
    windows = np.lib.stride_tricks.sliding_window_view(band > 0, (h, w))[0]  # (nx, h, w)
    return ~(windows & mask).any(axis=(1, 2))


class TetrisPlacer(PrivilegedPolicy):
    """Placement search over the visible pieces: every reachable rotation x column of the
    current piece (and, in a variant with hold, of the piece a hold would bring in), each
    scored with `WEIGHTS` on the board it would leave (`placement_scores`); then the
    rotations and moves that bring the piece there, pressed together, and a hard drop. Reads
    the engine's state, never changes it."""

    def __init__(self, weights: tuple[float, float, float, float] = WEIGHTS) -> None:
        self.weights = np.asarray(weights, dtype=np.float64)
        self._key: tuple[int, int, int] | None = None
        self._target: tuple[bytes, int] | None = None
        self._hold = False

    def act(self, env: gym.Env) -> np.ndarray:
        e: TetrisEnv = env.unwrapped  # type: ignore[assignment]
        g = e.game
        key = (id(e), e.episode, e.piece_serial)
        if key != self._key:
            self._key = key
            self._plan(e)
        if self._hold:
            self._hold = False
            return action(b=1)
        if self._target is None:
            return action(ARROW_UP)
        t = g.active_tetromino
        want_m, want_x = self._target
        a = int(t.matrix.tobytes() != want_m)
        arrow = ARROW_NONE
        if g.x < want_x:
            arrow = ARROW_RIGHT
        elif g.x > want_x:
            arrow = ARROW_LEFT
        if not a and arrow == ARROW_NONE:
            return action(ARROW_UP)
        can_turn = a and not g.collision(g.rotate(t, True), g.x, g.y)
        step = 1 if arrow == ARROW_RIGHT else -1
        can_move = arrow != ARROW_NONE and not g.collision(t, g.x + step, g.y)
        if not can_turn and not can_move:
            return action(ARROW_UP)  # blocked on the way: take what is here
        return action(arrow if can_move else ARROW_NONE, int(can_turn))

    def _plan(self, e: TetrisEnv) -> None:
        g = e.game
        self._hold, self._target = False, None
        best = self._best(e, g.active_tetromino, g.x, g.y)
        if e.p["hold"] and not g.has_swapped:
            held = g.holder.get_tetrominoes()
            other = held[0] if held else g.tetrominoes[g.queue.get_queue()[0]]
            alt = self._best(e, other, g.width_padded // 2 - other.matrix.shape[0] // 2, 0)
            if alt is not None and (best is None or alt[0] > best[0] + 1e-9):
                self._hold = True  # the next plan (a new piece_serial) places the held one
                return
        if best is not None:
            self._target = best[1]

    def _best(self, e: TetrisEnv, piece: Tetromino, x0: int,
              y0: int) -> tuple[float, tuple[bytes, int]] | None:
        g, pad, h, w = e.game, e.pad, e.height, e.width
        occupied = g.board[:h, pad:pad + w] > 0
        stats = board_stats(occupied)
        best: tuple[float, tuple[bytes, int]] | None = None
        seen: set[bytes] = set()
        m = piece
        for turn in range(4):
            if turn:
                m = g.rotate(m, True)
            free = free_columns(g.board, m.matrix > 0, y0)
            if not (0 <= x0 < len(free) and free[x0]):
                break  # this rotation cannot happen where the piece is
            mb = m.matrix.tobytes()
            if mb in seen:
                continue
            seen.add(mb)
            blocked = np.flatnonzero(~free)
            lo = int(blocked[blocked < x0].max()) + 1 if (blocked < x0).any() else 0
            hi = int(blocked[blocked > x0].min()) - 1 if (blocked > x0).any() else len(free) - 1
            xs = np.arange(lo, hi + 1)
            scores = placement_scores(occupied, m.matrix, xs - pad, self.weights, stats)
            i = int(np.argmax(scores))
            if np.isfinite(scores[i]) and (best is None or scores[i] > best[0] + 1e-9):
                best = (float(scores[i]), (mb, int(xs[i])))
        return best


class TetrisFamily(Family):
    """Tetris variants: board geometry, piece sets, gravity schedules, termination rules and
    reward shaping (see `sample_params` and the module docstring)."""

    name = NAME

    def sample_params(self, rng: np.random.Generator) -> dict[str, Any]:
        return sample_params(rng)

    def make_env(self, params: Mapping[str, Any]) -> TetrisEnv:
        return TetrisEnv(copy.deepcopy(dict(params)))

    def privileged_policy(self, params: Mapping[str, Any]) -> TetrisPlacer:
        return TetrisPlacer()
