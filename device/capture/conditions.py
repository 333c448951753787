"""Capture conditions: what a real capture chain does to a screen's pixels, as exact transforms.

A policy trained on bit-exact renders meets, through a real capture chain, a source that sends
limited-range RGB, a different gamma or white balance, 4:2:2 or 4:2:0 chroma, a window scaled
or moved, the host's mouse pointer over the picture, repeated and dropped frames, compression
and sensor noise. Each is a small named class here; the emulated capture path (the benches)
applies them to the frames a source delivers, and training applies them as augmentation, so
both see the same pixels. numpy and pillow only (the device never imports torch).

Every condition is called as ``condition(frame, rng)`` on an (H, W, 3|4) uint8 frame (RGB, or
RGBA whose alpha is passed through) with a ``numpy.random.Generator`` and returns a fresh
uint8 frame of the same shape, never a view of its input. The result is exact: integer
arithmetic or a lookup table computed once in float64 and rounded half up, so the same frame
and the same seed give the same bytes on every machine (JPEG: for one libjpeg build). Only
`Pointer` (without a fixed position), `FrameRepeat`, `FrameDrop` and `SensorNoise` draw from
``rng``; the others ignore it. `FrameRepeat` and `FrameDrop` act on the sequence: the first
returns the frame it returned before, the second returns None for a frame lost on the way
(its consumer delivers the next frame instead); `reset` forgets the sequence.

`Compose` applies several in order, `Within` one to a box of the frame. The pointwise
conditions (`QuantRange`, `Gamma`, `Gain`) expose their per-channel lookup tables
(`Pointwise.luts`), which compose exactly (`compose_luts`), and `random` class methods
draw one instance within the ranges of the robustness issue, for augmentation.
"""

from __future__ import annotations

import io
from abc import abstractmethod
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from device.capture.colour import TC358743_UYVY, Encoding, decode_uyvy, rgb_to_uyvy

#: Limited ("video", "TV") range of 8-bit R'G'B': black at 16, white at 235.
LIMITED_BLACK, LIMITED_WHITE = 16, 235


def _check(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] not in (3, 4):
        raise ValueError(f"frame {frame.shape} {frame.dtype}: expected (H, W, 3|4) uint8")
    return frame


def _with_rgb(frame: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """`rgb` (H, W, 3) with `frame`'s alpha, if it has one, as a fresh array."""
    if frame.shape[2] == 3:
        return np.ascontiguousarray(rgb, dtype=np.uint8)
    out = np.empty_like(frame)
    out[..., :3] = rgb
    out[..., 3] = frame[..., 3]
    return out


def _round_half_up(x: np.ndarray) -> np.ndarray:
    return np.floor(x + 0.5)


def apply_luts(frame: np.ndarray, luts: np.ndarray) -> np.ndarray:
    """`frame` with colour channel c replaced by ``luts[c][value]`` (luts: (3, 256) uint8); the
    alpha channel, if any, is kept."""
    frame = _check(frame)
    out = frame.copy()
    for c in range(3):
        out[..., c] = luts[c][frame[..., c]]
    return out


def compose_luts(first: np.ndarray, then: np.ndarray) -> np.ndarray:
    """The (3, 256) tables of applying `first`, then `then`: exactly the two in sequence."""
    return np.stack([then[c][first[c]] for c in range(3)])


IDENTITY_LUTS = np.tile(np.arange(256, dtype=np.uint8), (3, 1))


#: The pointwise conditions a chain's colour is drawn from, in the order a chain applies them:
#: the source's transfer curve and gain first, then the link's quantisation range.
COLOUR_KINDS = ("gamma", "gain", "range")


def random_colour_luts(rng: np.random.Generator, kinds: tuple[str, ...] = COLOUR_KINDS,
                       p: float = 0.5) -> np.ndarray | None:
    """A capture chain's colour drawn at random, as one (3, 256) table a colour: each of
    `kinds` (of COLOUR_KINDS) with probability `p`, within the ranges of its ``random``
    (`Gamma` +-0.3, `Gain` +-10% per channel, `QuantRange` either way), composed exactly in
    COLOUR_KINDS order; None when none was drawn (the nominal colour)."""
    drawn = {"gamma": Gamma.random, "gain": Gain.random, "range": QuantRange.random}
    luts = None
    for kind in COLOUR_KINDS:
        if kind in kinds and rng.random() < p:
            table = drawn[kind](rng).luts()
            luts = table if luts is None else compose_luts(luts, table)
    return luts


@runtime_checkable
class Condition(Protocol):
    """One capture condition: ``condition(frame, rng)`` -> a fresh frame (see the module)."""

    @property
    @abstractmethod
    def name(self) -> str:
        """A short label for tables: the condition and its setting."""

    @abstractmethod
    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """The frame as the capture chain delivers it (None: it was lost on the way)."""

    def reset(self) -> None:  # noqa: B027  (most conditions keep no state)
        """Forget any state carried from frame to frame (a new sequence starts)."""


class Pointwise(Condition):
    """A condition that maps each colour value through a per-channel table."""

    @abstractmethod
    def luts(self) -> np.ndarray:
        """The (3, 256) uint8 tables, R, G, B."""

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return apply_luts(frame, self.luts())


@dataclass(frozen=True)
class QuantRange(Pointwise):
    """A quantisation range mismatch between source and sink.

    ``"full_to_limited"``: the source sends limited range (16-235) and the sink takes it as
    full: ``y = 16 + floor((219 x + 127) / 255)`` (0 -> 16, 255 -> 235; contrast shrinks).
    ``"limited_to_full"``: the source sends full range and the sink expands it as if limited:
    ``y = clamp(floor((255 (x - 16) + 109) / 219), 0, 255)`` (16 -> 0, 235 -> 255; blacks and
    whites clip). The second undoes the first to within one code value.
    """

    direction: str = "full_to_limited"

    DIRECTIONS = ("full_to_limited", "limited_to_full")

    def __post_init__(self) -> None:
        if self.direction not in self.DIRECTIONS:
            raise ValueError(f"direction = {self.direction!r}: one of "
                             f"{', '.join(self.DIRECTIONS)}")

    @property
    def name(self) -> str:
        return "range full->limited" if self.direction == "full_to_limited" \
            else "range limited->full"

    def luts(self) -> np.ndarray:
        x = np.arange(256, dtype=np.int64)
        span = LIMITED_WHITE - LIMITED_BLACK  # 219
        if self.direction == "full_to_limited":
            y = LIMITED_BLACK + (span * x + 127) // 255
        else:
            y = np.clip((255 * (x - LIMITED_BLACK) + span // 2) // span, 0, 255)
        return np.tile(y.astype(np.uint8), (3, 1))

    @classmethod
    def random(cls, rng: np.random.Generator) -> QuantRange:
        return cls(cls.DIRECTIONS[int(rng.integers(2))])


@dataclass(frozen=True)
class Gamma(Pointwise):
    """A source whose transfer curve is off: ``y = round(255 (x / 255) ** (1 + delta))``
    (``delta`` 0 is the identity; +0.3 darkens the mid-tones, -0.3 lightens them)."""

    delta: float = 0.0

    def __post_init__(self) -> None:
        if not -1.0 < self.delta:
            raise ValueError(f"delta = {self.delta}: must be > -1 (the exponent 1 + delta > 0)")

    @property
    def name(self) -> str:
        return f"gamma {self.delta:+g}"

    def luts(self) -> np.ndarray:
        x = np.arange(256, dtype=np.float64) / 255.0
        y = _round_half_up(255.0 * x ** (1.0 + self.delta))
        return np.tile(np.clip(y, 0, 255).astype(np.uint8), (3, 1))

    @classmethod
    def random(cls, rng: np.random.Generator, spread: float = 0.3) -> Gamma:
        return cls(float(rng.uniform(-spread, spread)))


@dataclass(frozen=True)
class Gain(Pointwise):
    """Gain and white balance: channel c scaled by ``gains[c]``, ``y = clamp(round(g x))``;
    equal gains are a brightness (exposure) change, unequal ones a white balance."""

    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.gains) != 3 or min(self.gains) < 0:
            raise ValueError(f"gains = {self.gains}: three factors >= 0 (R, G, B)")

    @property
    def name(self) -> str:
        r, g, b = self.gains
        if r == g == b:
            return f"gain x{r:g}"
        return f"white balance x({r:g}, {g:g}, {b:g})"

    def luts(self) -> np.ndarray:
        x = np.arange(256, dtype=np.float64)
        return np.stack([np.clip(_round_half_up(g * x), 0, 255).astype(np.uint8)
                         for g in self.gains])

    @classmethod
    def random(cls, rng: np.random.Generator, spread: float = 0.1) -> Gain:
        return cls(tuple(float(g) for g in rng.uniform(1 - spread, 1 + spread, 3)))


@dataclass(frozen=True)
class Chroma422(Condition):
    """The frame through a 4:2:2 Y'CbCr bus: `device.capture.colour.rgb_to_uyvy` (pixel
    pairs share one chroma, the encoding's range) and `decode_uyvy` back, as a TC358743 and
    the emulated source's UYVY wire format deliver it. The width must be even."""

    encoding: Encoding = TC358743_UYVY

    @property
    def name(self) -> str:
        return "chroma 4:2:2"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        frame = _check(frame)
        rgb = np.ascontiguousarray(frame[..., :3])
        return _with_rgb(frame, decode_uyvy(rgb_to_uyvy(rgb, self.encoding), self.encoding))


@dataclass(frozen=True)
class Chroma420(Condition):
    """4:2:0 chroma: the 4:2:2 bus of `Chroma422`, then each chroma sample averaged with the
    one in the row below, ``(a + b + 1) >> 1``, both rows taking it (a last odd row keeps its
    own). The width must be even."""

    encoding: Encoding = TC358743_UYVY

    @property
    def name(self) -> str:
        return "chroma 4:2:0"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        frame = _check(frame)
        bus = rgb_to_uyvy(np.ascontiguousarray(frame[..., :3]), self.encoding)
        rows = bus.shape[0] - bus.shape[0] % 2
        chroma = bus[:rows].reshape(rows // 2, 2, -1, 4)[..., [0, 2]].astype(np.uint16)
        mean = ((chroma[:, 0] + chroma[:, 1] + 1) >> 1).astype(np.uint8)
        pairs = bus[:rows].reshape(rows // 2, 2, -1, 4)
        pairs[:, 0, :, 0] = pairs[:, 1, :, 0] = mean[..., 0]
        pairs[:, 0, :, 2] = pairs[:, 1, :, 2] = mean[..., 1]
        return _with_rgb(frame, decode_uyvy(bus, self.encoding))


def _blank_like(frame: np.ndarray) -> np.ndarray:
    """A black desktop of `frame`'s shape (alpha opaque)."""
    out = np.zeros_like(frame)
    if frame.shape[2] == 4:
        out[..., 3] = 255
    return out


@dataclass(frozen=True)
class WindowScale(Condition):
    """The picture scaled by `scale` about `origin` (x, y), nearest neighbour on pixel
    centres: output pixel p takes input pixel ``origin + floor((p - origin + 0.5) / scale)``;
    pixels that fall outside the input are the black desktop. A host window drawn larger or
    smaller (display scaling) while the device's crop stays where it was configured."""

    scale: float = 1.0
    origin: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"scale = {self.scale}: must be > 0")

    @property
    def name(self) -> str:
        return f"window scale x{self.scale:g}"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        frame = _check(frame)
        h, w = frame.shape[:2]
        ox, oy = self.origin
        xs = ox + np.floor((np.arange(w) - ox + 0.5) / self.scale).astype(np.int64)
        ys = oy + np.floor((np.arange(h) - oy + 0.5) / self.scale).astype(np.int64)
        out = _blank_like(frame)
        cols, rows = (xs >= 0) & (xs < w), (ys >= 0) & (ys < h)
        out[np.ix_(rows, cols)] = frame[np.ix_(ys[rows], xs[cols])]
        return out


@dataclass(frozen=True)
class WindowOffset(Condition):
    """The picture moved by (dx, dy) pixels (right, down); what moves in is the black desktop.
    A host window moved while the device's crop stays where it was configured."""

    dx: int = 0
    dy: int = 0

    @property
    def name(self) -> str:
        return f"window offset ({self.dx:+d}, {self.dy:+d}) px"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        frame = _check(frame)
        h, w = frame.shape[:2]
        out = _blank_like(frame)
        dx, dy = int(self.dx), int(self.dy)
        if abs(dx) < w and abs(dy) < h:
            out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
                frame[max(-dy, 0):h - max(dy, 0), max(-dx, 0):w - max(dx, 0)]
        return out


#: The host's mouse pointer: an arrow 12 wide, 19 high, hot spot at its tip (0, 0);
#: "B" black outline, "W" white fill, "." transparent.
ARROW = (
    "B...........",
    "BB..........",
    "BWB.........",
    "BWWB........",
    "BWWWB.......",
    "BWWWWB......",
    "BWWWWWB.....",
    "BWWWWWWB....",
    "BWWWWWWWB...",
    "BWWWWWWWWB..",
    "BWWWWWWWWWB.",
    "BWWWWWWBBBBB",
    "BWWWBWWB....",
    "BWWBBWWB....",
    "BWB..BWWB...",
    "BB...BWWB...",
    "B.....BWWB..",
    "......BWWB..",
    ".......BB...",
)


def _sprite(rows: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(mask, colour) of a sprite: mask (h, w) bool, colour (h, w) uint8 (0 or 255)."""
    grid = np.array([list(r) for r in rows])
    return grid != ".", np.where(grid == "W", 255, 0).astype(np.uint8)


@dataclass(frozen=True)
class Pointer(Condition):
    """The host's mouse pointer drawn over the picture, its tip at `at` (x, y); with `at`
    None a position is drawn uniformly from `region` (x, y, width, height; the whole frame by
    default) on every call. The sprite is `ARROW`, clipped at the frame's edges."""

    at: tuple[int, int] | None = None
    region: tuple[int, int, int, int] | None = None
    sprite: tuple[str, ...] = ARROW

    @property
    def name(self) -> str:
        return "pointer" if self.at is None else f"pointer at {self.at}"

    def position(self, frame: np.ndarray, rng: np.random.Generator) -> tuple[int, int]:
        """Where the tip goes for this call (a draw from `rng` unless `at` is fixed)."""
        if self.at is not None:
            return self.at
        x, y, w, h = self.region or (0, 0, frame.shape[1], frame.shape[0])
        return int(x + rng.integers(w)), int(y + rng.integers(h))

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        frame = _check(frame)
        px, py = self.position(frame, rng)
        mask, colour = _sprite(self.sprite)
        out = frame.copy()
        h, w = frame.shape[:2]
        sh, sw = mask.shape
        x0, y0, x1, y1 = max(px, 0), max(py, 0), min(px + sw, w), min(py + sh, h)
        if x0 >= x1 or y0 >= y1:
            return out
        m = mask[y0 - py:y1 - py, x0 - px:x1 - px]
        c = colour[y0 - py:y1 - py, x0 - px:x1 - px]
        region = out[y0:y1, x0:x1, :3]
        region[m] = c[m][:, None]
        return out


@dataclass
class FrameRepeat(Condition):
    """A frame repeated: with probability `p` (one draw from ``rng`` per call) the frame
    returned is the one returned before, as when the capture delivers a stale buffer or the
    host did not present a new frame in time; the first frame of a sequence is never one."""

    p: float = 0.1
    _last: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p < 1.0:
            raise ValueError(f"p = {self.p}: must be in [0, 1)")

    @property
    def name(self) -> str:
        return f"frame repeats {self.p:.0%}"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        frame = _check(frame)
        repeat = rng.random() < self.p
        if repeat and self._last is not None and self._last.shape == frame.shape:
            return self._last.copy()
        self._last = frame.copy()
        return frame.copy()

    def reset(self) -> None:
        self._last = None


@dataclass(frozen=True)
class FrameDrop(Condition):
    """A frame lost: with probability `p` (one draw per call) None, and the consumer gets
    the next frame instead, so the host's picture moved on by a frame the policy never saw."""

    p: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.p < 1.0:
            raise ValueError(f"p = {self.p}: must be in [0, 1)")

    @property
    def name(self) -> str:
        return f"frame drops {self.p:.0%}"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        frame = _check(frame)
        return None if rng.random() < self.p else frame.copy()


@dataclass(frozen=True)
class Jpeg(Condition):
    """JPEG compression on the way (a network or USB video stream): pillow's encoder at
    `quality` (its default 4:2:0 chroma subsampling) and its decoder back."""

    quality: int = 75

    def __post_init__(self) -> None:
        if not 1 <= self.quality <= 95:
            raise ValueError(f"quality = {self.quality}: must be in 1..95")

    @property
    def name(self) -> str:
        return f"JPEG q{self.quality}"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        from PIL import Image

        frame = _check(frame)
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(frame[..., :3])).save(buf, "JPEG",
                                                                    quality=self.quality)
        buf.seek(0)
        with Image.open(buf) as image:
            rgb = np.asarray(image.convert("RGB"))
        return _with_rgb(frame, rgb)


@dataclass(frozen=True)
class SensorNoise(Condition):
    """Gaussian noise of standard deviation `sigma` code values on every colour sample, drawn
    from ``rng``: ``y = clamp(floor(x + n + 0.5), 0, 255)``."""

    sigma: float = 2.0

    def __post_init__(self) -> None:
        if self.sigma < 0:
            raise ValueError(f"sigma = {self.sigma}: must be >= 0")

    @property
    def name(self) -> str:
        return f"sensor noise sigma {self.sigma:g}"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        frame = _check(frame)
        noise = rng.normal(0.0, self.sigma, frame.shape[:2] + (3,))
        rgb = np.clip(_round_half_up(frame[..., :3] + noise), 0, 255)
        return _with_rgb(frame, rgb.astype(np.uint8))


@dataclass(frozen=True)
class Identity(Condition):
    """No condition: the frame as rendered (the nominal path)."""

    @property
    def name(self) -> str:
        return "nominal"

    def __call__(self, frame: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return _check(frame).copy()


@dataclass(frozen=True)
class Compose(Condition):
    """Several conditions in order; a frame one of them drops is dropped (None)."""

    conditions: tuple[Condition, ...]
    label: str | None = None

    @property
    def name(self) -> str:
        return self.label or " + ".join(c.name for c in self.conditions)

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        out: np.ndarray | None = _check(frame)
        for condition in self.conditions:
            out = condition(out, rng)
            if out is None:
                return None
        return out if len(self.conditions) else frame.copy()

    def reset(self) -> None:
        for condition in self.conditions:
            condition.reset()


@dataclass(frozen=True)
class Within(Condition):
    """`condition` applied to the box (x, y, width, height) of the frame only, the rest kept
    as it is; the condition's coordinates (an origin, a pointer position) are then the box's.

    For a consumer that reads only part of the frame (the device's crop) this is the whole
    frame's condition at a fraction of the cost, exactly, when the box holds every pixel the
    part depends on: for `WindowScale` and `WindowOffset` the pixels they sample, for `Jpeg`
    and `Chroma420` a box whose corner is on the 16-pixel MCU grid and an 8-pixel margin
    (the decoder's chroma upsampling reads neighbouring blocks).
    """

    box: tuple[int, int, int, int]
    condition: Condition

    @property
    def name(self) -> str:
        return self.condition.name

    def __call__(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        frame = _check(frame)
        x, y, w, h = self.box
        inner = self.condition(frame[y:y + h, x:x + w], rng)
        if inner is None:
            return None
        out = frame.copy()
        out[y:y + h, x:x + w] = inner
        return out

    def reset(self) -> None:
        self.condition.reset()
