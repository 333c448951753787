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
candidates at every offset ±3 px with all points. The best offset is **found** when its
mean mismatch is at most ``found_threshold`` (12). When no offset is, the window may have been
drawn larger or smaller (display scaling): the search runs again for each of ``scales``
(0.90..1.10 in steps of 0.02 by default) with the signature's rings placed on the scaled crop
(the rings keep their depths at each edge, their points along the edges spread by the
scale), coarse over every scale and offset, then all points around the best few, then every
size 1 px apart between the best scale's neighbours, close to where it was. The best
scale and offset found give the crop its new place and size (the preprocess pass resamples
any crop to the encoder's input). Else the crop stays
lost and the search runs again ``search_every`` (30) frames later.

A frame given as UYVY bus bytes is compared on its luma (the odd bytes: a view, no
conversion); an RGB(A) frame on its three colour channels.

Cost (tests/device/test_crop_check.py, one shared x86 core, 1920x1080 frame, 1280x720 crop,
``step = 4``): one check reads ~4,000 points x 3 channels, 0.2-0.4 ms (every 4th frame by
default); a search, only while lost and once per ``search_every`` frames, ~120 ms at the
crop's own size; when no offset there matches, the pass over the 10 other scales makes the
whole search about 5.5x as long (185 vs 1,022 ms, medians of 7 interleaved, same frame,
on this 2-core VM at load average 5).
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
    was not checked), "moved" (lost and found again at ``offset``, with ``size`` if its scale
    changed: use :meth:`CropCheck.crop_at`), or "lost";
    ``mismatch`` is the (inner, outer) mean absolute difference at the crop (for "moved": at
    the place found), None when this frame was not measured."""

    state: str
    mismatch: tuple[float, float] | None = None
    offset: tuple[int, int] = (0, 0)
    checked: bool = False
    size: tuple[int, int] | None = None
    """For "moved": the crop's (width, height) where the window was found drawn at another
    scale; None when it keeps the recorded size."""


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


def _scale_axis(c: np.ndarray, size: int, new: int) -> np.ndarray:
    """Ring coordinates ``c`` along one axis of a crop ``size`` long, placed on one ``new``
    long: points within the rings' depth of the start stay, those near the end keep their
    distance from it, and the points between spread in proportion."""
    if new == size:
        return c
    depth = max(DEPTHS)
    spread = np.rint(c * ((new - 1) / max(size - 1, 1))).astype(c.dtype)
    return np.where(c <= depth, c, np.where(c >= size - 1 - depth, c - size + new, spread))


def _score(mismatch: np.ndarray) -> np.ndarray:
    """(K,) mean of each row's measured rings (inf where neither was measured)."""
    finite = np.isfinite(mismatch)
    n = finite.sum(axis=1)
    score = np.where(finite, mismatch, 0).sum(axis=1) / np.maximum(n, 1)
    return np.where(n > 0, score, np.inf)


SCALES = tuple(round(0.90 + 0.02 * i, 2) for i in range(11))
"""Scales a lost window is searched at when no offset at its own size matches (1.0 skipped)."""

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
                 search_every: int = 30, scales: tuple[float, ...] = SCALES) -> None:
        if every < 1 or step < 1 or search < 0:
            raise ValueError("every and step must be >= 1, search >= 0")
        if not 0 <= found_threshold <= lost_threshold:
            raise ValueError("need 0 <= found_threshold <= lost_threshold")
        for s in scales:
            if not 0.5 <= s <= 2.0:
                raise ValueError(f"scales: {s} is outside 0.5..2.0")
        self.scales = tuple(s for s in scales if s != 1.0)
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
                  blurred: bool = False, size: tuple[int, int] | None = None) -> np.ndarray:
        """(K, 2) inner/outer mismatch of the signature placed at crop origins (x, y)[K] of
        ``plane`` (coordinates relative to it); inf for a ring with under half its points in
        ``plane``. ``blurred``: the box-blurred signature (``plane`` blurred too); ``size``:
        the rings placed on a crop of this (width, height) instead of the recorded one."""
        h, w = plane.shape[:2]
        out = np.full((len(x), 2), np.inf)
        crop = self._ref[0]
        for r, (ys, xs, ref) in enumerate(self._ref[2 if blurred else 1]):
            ys, xs, ref = ys[::sparse], xs[::sparse], ref[::sparse]
            if len(ys) == 0:
                continue
            if size is not None:
                xs = _scale_axis(xs, crop.width, size[0])
                ys = _scale_axis(ys, crop.height, size[1])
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
        ref = self._ref[0]
        size = None if (crop.width, crop.height) == (ref.width, ref.height) else (
            crop.width, crop.height)  # found again at another scale
        here = self._mismatch(plane, np.array([crop.x]), np.array([crop.y]), size=size)[0]
        here = (float(here[0]), float(here[1]))
        if not self.lost:
            if _score(np.array([here]))[0] <= self.lost_threshold:
                return Verdict("ok", here, checked=True)
            self.lost = True
        return self._search(plane, crop, here)

    def _search(self, plane: np.ndarray, crop, here: tuple[float, float]) -> Verdict:
        self.searches += 1
        ref = self._ref[0]
        found = self._search_sizes(plane, crop, [None])
        if found[0] > self.found_threshold and self.scales:
            sizes = [(round(ref.width * s), round(ref.height * s)) for s in self.scales]
            at_scale = self._search_sizes(plane, crop, sizes)
            if at_scale[3] is not None:  # then 1 px sizes between its neighbours, close by
                scale = at_scale[3][0] / ref.width
                half = max(np.diff(sorted({*self.scales, 1.0})).max() / 2, 1 / ref.width)
                steps = np.arange(-half, half + 1e-9, 1 / ref.width)
                sizes = sorted({(round(ref.width * (scale + d)), round(ref.height * (scale + d)))
                                for d in steps} - {(ref.width, ref.height)})
                near = (ref.x + at_scale[2][0], ref.y + at_scale[2][1])
                # at a scale between two of the grid's, the best offset there lines up one
                # edge only: it can be off by up to the size difference
                radius = int(np.ceil(half * max(ref.width, ref.height))) + 4
                refined = self._search_sizes(plane, crop, sizes, near=near, radius=radius)
                at_scale = min(at_scale, refined, key=lambda f: f[0])
            found = min(found, at_scale, key=lambda f: f[0])
        score, mismatch, offset, size = found
        if score > self.found_threshold:
            return Verdict("lost", here, checked=True)
        self.lost = False
        return Verdict("moved", mismatch, offset, checked=True, size=size)

    def _search_sizes(self, plane: np.ndarray, crop, sizes: list[tuple[int, int] | None],
                      near: tuple[int, int] | None = None, radius: int | None = None):
        """The best (score, (inner, outer), offset, size) for the signature placed on crops of
        ``sizes`` (None: the recorded size) within ±``radius`` (default ±search) px of
        ``near`` (default: ``crop``'s place): a coarse pass over every size and offset on the
        blurred frame, then all points around the best few. The score is inf when no such
        crop fits in the frame."""
        h, w = plane.shape[:2]
        ref = self._ref[0]
        x0, y0 = ref.x, ref.y  # offsets from the place it was recorded at
        near = near or (crop.x, crop.y)  # search around the last good place
        cx, cy = near[0] - x0, near[1] - y0
        r = self.search if radius is None else radius
        boxes = []
        for size in sizes:
            cw, ch = size or (ref.width, ref.height)
            lo_x, hi_x = max(-x0, cx - r), min(w - cw - x0, cx + r)
            lo_y, hi_y = max(-y0, cy - r), min(h - ch - y0, cy + r)
            if lo_x <= hi_x and lo_y <= hi_y:
                boxes.append((size, lo_x, hi_x, lo_y, hi_y, cw, ch))
        if not boxes:
            return (np.inf, (np.inf, np.inf), (0, 0), None)
        ya = max(y0 + min(b[3] for b in boxes) - 4, 0)
        xa = max(x0 + min(b[1] for b in boxes) - 4, 0)
        yb = min(y0 + max(b[4] + b[6] for b in boxes) + 4, h)
        xb = min(x0 + max(b[2] + b[5] for b in boxes) + 4, w)
        blur = _box(plane, ya, yb, xa, xb)  # one blurred region for every size
        coarse = []  # (score, box index, ox, oy)
        for k, (size, lo_x, hi_x, lo_y, hi_y, _, _) in enumerate(boxes):
            gx, gy = np.meshgrid(np.arange(lo_x, hi_x + 1, 4), np.arange(lo_y, hi_y + 1, 4))
            gx, gy = gx.ravel(), gy.ravel()
            score = _score(self._mismatch(blur, gx + x0 - xa, gy + y0 - ya, sparse=4,
                                          blurred=True, size=size))
            coarse += [(score[i], k, gx[i], gy[i]) for i in np.argsort(score)[:4]]
        coarse.sort(key=lambda c: c[0])
        best = (np.inf, (np.inf, np.inf), (0, 0), None)
        for _, k, gx, gy in coarse[:4]:
            size, lo_x, hi_x, lo_y, hi_y, _, _ = boxes[k]
            fx, fy = [], []
            for dy in range(-3, 4):
                for dx in range(-3, 4):
                    ox, oy = gx + dx, gy + dy
                    if lo_x <= ox <= hi_x and lo_y <= oy <= hi_y:
                        fx.append(ox)
                        fy.append(oy)
            fine = self._mismatch(plane, np.array(fx) + x0, np.array(fy) + y0, size=size)
            scores = _score(fine)
            j = int(np.argmin(scores))
            if scores[j] < best[0]:
                best = (float(scores[j]), (float(fine[j][0]), float(fine[j][1])),
                        (int(fx[j]), int(fy[j])), size)
        return best

    def crop_at(self, offset: tuple[int, int], size: tuple[int, int] | None = None):
        """The recorded crop moved by ``offset`` and, if given, resized to ``size`` (width,
        height): a CropWindow when the record was one."""
        c = self._ref[0]
        width, height = size or (c.width, c.height)
        moved = dict(x=c.x + offset[0], y=c.y + offset[1], width=width, height=height)
        try:
            return type(c)(**moved)
        except TypeError:
            return Window(**moved)
