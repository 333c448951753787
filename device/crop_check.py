"""Does the configured crop still hold the task's window? A cheap border check (numpy only).

When the crop is set (the first frame, or the crop derived again after a mode change) the
check records a *signature* of the crop's border: the pixels of two thin rings along the
crop's edges, sampled every ``step`` px along each edge: an **inner** ring at depths 0 and 2
px inside the crop (the window's frame) and an **outer** ring at depths 0 and 2 px outside it
(the desktop around the window; the parts outside the frame are left out). The interior is
never looked at, so the window's own changing content (a game animating) does not count.

Every ``every`` frames the rings are read again at the crop and compared, as the mean
absolute difference (0..255) of each ring with its record. The crop is **lost** when the mean
of the two rings' mismatches exceeds ``lost_threshold`` (24): a moved window changes both
rings (or, on a plain desktop, its own inner ring completely), while small changes along one
ring (a pointer, a clock on the desktop) stay under it. A lost crop is searched for in a
bounded neighbourhood (±``search`` px, the whole crop staying in the frame), coarse to fine:
every 4th offset with every 4th sample point on a 7x7 box blur, then the best few
candidates at every offset ±3 px with all points. The best
offset is **found** when its mean mismatch is at most ``found_threshold`` (12); else the crop
stays lost and the search runs again ``search_every`` (30) frames later.

A frame given as UYVY bus bytes is compared on its luma (the odd bytes: a view, no
conversion); an RGB(A) frame on its three colour channels.

Cost (tests/device/test_crop_check.py, one shared x86 core, 1920x1080 frame, 1280x720 crop,
``step = 4``): one check reads ~4,000 points x 3 channels, 0.2-0.4 ms (every 4th frame by
default); a search, only while lost and once per ``search_every`` frames, ~120 ms.
What it cannot see: a window moved along a border that looks the same shifted (a uniform
frame on a uniform desktop), and a crop already wrong at the first frame. A game whose
content changes strongly all along the crop's edges can read as lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEPTHS = (0, 2)
"""Depths (px) of the sample lines inside and outside each edge of the crop."""


@dataclass(frozen=True)
class Window:
    """A crop: x, y, width, height (duck-typed as shaders.preprocess.CropWindow)."""

    x: int
    y: int
    width: int
    height: int


@dataclass(frozen=True)
class Verdict:
    """The outcome of one frame: ``state`` is "ok" (the crop holds the window, or this frame
    was not checked), "moved" (lost and found again at ``offset``: use ``crop``), or "lost";
    ``mismatch`` is the (inner, outer) mean absolute difference at the crop (for "moved": at
    the place found), None when this frame was not measured."""

    state: str
    mismatch: tuple[float, float] | None = None
    offset: tuple[int, int] = (0, 0)
    checked: bool = False


def frame_plane(frame) -> np.ndarray:
    """The (H, W) or (H, W, C) array a frame is compared on: UYVY luma, or RGB."""
    uyvy = getattr(frame, "uyvy", None)
    if uyvy is not None:
        return uyvy[:, 1::2]
    pixels = frame.pixels if hasattr(frame, "pixels") else frame
    return pixels[..., :3] if pixels.ndim == 3 else pixels


def _ring(width: int, height: int, step: int, outside: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sample points (ys, xs) of a ring relative to the crop's top-left corner."""
    along_x = np.arange(0, width, step)
    along_y = np.arange(0, height, step)
    ys, xs = [], []
    for d in DEPTHS:
        top, bottom = (-1 - d, height + d) if outside else (d, height - 1 - d)
        left, right = (-1 - d, width + d) if outside else (d, width - 1 - d)
        ys += [np.full_like(along_x, top), np.full_like(along_x, bottom), along_y, along_y]
        xs += [along_x, along_x, np.full_like(along_y, left), np.full_like(along_y, right)]
    return np.concatenate(ys), np.concatenate(xs)


def _score(mismatch: np.ndarray) -> np.ndarray:
    """(K,) mean of each row's measured rings (inf where neither was measured)."""
    finite = np.isfinite(mismatch)
    n = finite.sum(axis=1)
    score = np.where(finite, mismatch, 0).sum(axis=1) / np.maximum(n, 1)
    return np.where(n > 0, score, np.inf)


BOX = 3
"""Half-width of the box blur (7x7) that the coarse stage of the search compares on."""


def _box(plane: np.ndarray, ya: int, yb: int, xa: int, xb: int) -> np.ndarray:
    """The 7x7 box mean of ``plane`` (its channels averaged) at each pixel of rows ya..yb-1,
    columns xa..xb-1 (edges repeated past the frame), by an integral image (exact in int32)."""
    h, w = plane.shape[:2]
    r, k = BOX, 2 * BOX + 1
    sub = plane[max(ya - r, 0):min(yb + r, h), max(xa - r, 0):min(xb + r, w)]
    channels = sub.shape[2] if sub.ndim == 3 else 1
    sub = sub.sum(axis=2, dtype=np.int32) if sub.ndim == 3 else sub.astype(np.int32)
    pad = [(max(ya - r, 0) - (ya - r), yb + r - min(yb + r, h)),
           (max(xa - r, 0) - (xa - r), xb + r - min(xb + r, w))]
    c = np.pad(np.pad(sub, pad, mode="edge").cumsum(0).cumsum(1), [(1, 0), (1, 0)])
    box = c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]
    return (box / (k * k * channels)).astype(np.float32)


class CropCheck:
    """The border check of one crop; see the module. Call :meth:`check` on every frame."""

    def __init__(self, every: int = 4, step: int = 4, lost_threshold: float = 24.0,
                 found_threshold: float = 12.0, search: int = 64,
                 search_every: int = 30) -> None:
        if every < 1 or step < 1 or search < 0:
            raise ValueError("every and step must be >= 1, search >= 0")
        if not 0 <= found_threshold <= lost_threshold:
            raise ValueError("need 0 <= found_threshold <= lost_threshold")
        self.every, self.step, self.search = every, step, search
        self.search_every = max(search_every, every)
        self.lost_threshold, self.found_threshold = lost_threshold, found_threshold
        self.lost = False
        self.checks = self.searches = 0
        self._ref: tuple | None = None
        self._frames = 0

    def forget(self) -> None:
        """The crop was (re)derived: the next frame records a new signature."""
        self._ref, self.lost, self._frames = None, False, 0

    # --- signature --------------------------------------------------------------------------

    def _record(self, plane: np.ndarray, crop) -> None:
        h, w = plane.shape[:2]
        rings = []
        for outside in (False, True):
            ys, xs = _ring(crop.width, crop.height, self.step, outside)
            ay, ax = ys + crop.y, xs + crop.x
            keep = (ay >= 0) & (ay < h) & (ax >= 0) & (ax < w)
            ys, xs = ys[keep], xs[keep]
            rings.append((ys, xs, plane[ys + crop.y, xs + crop.x].astype(np.int16)))
        ya, xa = max(crop.y - 4, 0), max(crop.x - 4, 0)
        blur = _box(plane, ya, min(crop.y + crop.height + 4, h), xa,
                    min(crop.x + crop.width + 4, w))
        blurred = [(ys, xs, blur[ys + crop.y - ya, xs + crop.x - xa]) for ys, xs, _ in rings]
        self._ref = (crop, rings, blurred)

    def _mismatch(self, plane: np.ndarray, x: np.ndarray, y: np.ndarray, sparse: int = 1,
                  blurred: bool = False) -> np.ndarray:
        """(K, 2) inner/outer mismatch of the signature placed at crop origins (x, y)[K] of
        ``plane`` (coordinates relative to it); inf for a ring with under half its points in
        ``plane``. ``blurred``: the box-blurred signature (``plane`` blurred too)."""
        h, w = plane.shape[:2]
        out = np.full((len(x), 2), np.inf)
        for r, (ys, xs, ref) in enumerate(self._ref[2 if blurred else 1]):
            ys, xs, ref = ys[::sparse], xs[::sparse], ref[::sparse]
            if len(ys) == 0:
                continue
            ay = ys[None, :] + y[:, None]
            ax = xs[None, :] + x[:, None]
            inside = (ay >= 0) & (ay < h) & (ax >= 0) & (ax < w)
            got = plane[np.clip(ay, 0, h - 1), np.clip(ax, 0, w - 1)]
            got = got if blurred else got.astype(np.int16)
            diff = np.abs(got - ref[None])
            if diff.ndim == 3:
                diff = diff.mean(axis=2)
            n = inside.sum(axis=1)
            m = np.where(inside, diff, 0).sum(axis=1) / np.maximum(n, 1)
            out[:, r] = np.where(n * 2 >= len(ys), m, np.inf)
        return out

    # --- per frame ---------------------------------------------------------------------------

    def check(self, frame, crop) -> Verdict:
        """This frame's verdict for ``crop`` (its signature is recorded at the first call
        after construction or :meth:`forget`)."""
        plane = frame_plane(frame)
        if self._ref is None:
            self._record(plane, crop)
            return Verdict("ok")
        self._frames += 1
        if self.lost and self._frames % self.search_every:
            return Verdict("lost")
        if self._frames % self.every:
            return Verdict("lost" if self.lost else "ok")
        self.checks += 1
        here = self._mismatch(plane, np.array([crop.x]), np.array([crop.y]))[0]
        here = (float(here[0]), float(here[1]))
        if not self.lost:
            if _score(np.array([here]))[0] <= self.lost_threshold:
                return Verdict("ok", here, checked=True)
            self.lost = True
        return self._search(plane, crop, here)

    def _search(self, plane: np.ndarray, crop, here: tuple[float, float]) -> Verdict:
        self.searches += 1
        h, w = plane.shape[:2]
        x0, y0 = self._ref[0].x, self._ref[0].y  # offsets from the place it was recorded at
        cx, cy = crop.x - x0, crop.y - y0  # search around the last good place
        lo_x, hi_x = max(-x0, cx - self.search), min(w - crop.width - x0, cx + self.search)
        lo_y, hi_y = max(-y0, cy - self.search), min(h - crop.height - y0, cy + self.search)
        if lo_x > hi_x or lo_y > hi_y:
            return Verdict("lost", here, checked=True)
        gx, gy = np.meshgrid(np.arange(lo_x, hi_x + 1, 4), np.arange(lo_y, hi_y + 1, 4))
        gx, gy = gx.ravel(), gy.ravel()
        ya, xa = max(y0 + lo_y - 4, 0), max(x0 + lo_x - 4, 0)
        blur = _box(plane, ya, min(y0 + hi_y + crop.height + 4, h), xa,
                    min(x0 + hi_x + crop.width + 4, w))
        coarse = _score(self._mismatch(blur, gx + x0 - xa, gy + y0 - ya, sparse=4,
                                       blurred=True))
        best = np.argsort(coarse)[:4]
        fx, fy = [], []
        for i in best:
            for dy in range(-3, 4):
                for dx in range(-3, 4):
                    ox, oy = gx[i] + dx, gy[i] + dy
                    if lo_x <= ox <= hi_x and lo_y <= oy <= hi_y:
                        fx.append(ox)
                        fy.append(oy)
        fx, fy = np.array(fx), np.array(fy)
        fine = self._mismatch(plane, fx + x0, fy + y0)
        j = int(np.argmin(_score(fine)))
        inner, outer = (float(v) for v in fine[j])
        offset = (int(fx[j]), int(fy[j]))
        if _score(fine[j:j + 1])[0] <= self.found_threshold:
            self.lost = False
            return Verdict("moved", (inner, outer), offset, checked=True)
        return Verdict("lost", here, checked=True)

    def crop_at(self, offset: tuple[int, int]):
        """The recorded crop moved by ``offset`` (a CropWindow when the record was one)."""
        c = self._ref[0]
        moved = dict(x=c.x + offset[0], y=c.y + offset[1], width=c.width, height=c.height)
        try:
            return type(c)(**moved)
        except TypeError:
            return Window(**moved)
