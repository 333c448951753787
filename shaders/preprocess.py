"""The preprocess step: a captured RGBA8 frame of any size -> one RGBA texture of encoder input.

Defined once here and computed identically by the training environments, the numpy reference
and the GLSL preprocess pass. A crop window of the frame (the whole frame by default) is resized
to the encoder's input with one of two filters:

``nearest`` (the default, and all a bundle without a ``preprocess`` entry knows): output column
``x`` reads source column

    crop.x + floor((2 * x + 1) * crop.width / (2 * out_width))

(the source texel under the output texel's centre), and likewise for rows.

``area``: output column ``x`` averages the source columns ``[lo(x), hi(x))`` with

    lo(x) = crop.x + floor(x * crop.width / out_width)
    hi(x) = crop.x + max(floor((x + 1) * crop.width / out_width), lo(x) - crop.x + 1)

(a partition of the window into boxes of ``floor`` or ``ceil`` of the ratio texels; one texel
each when enlarging), and likewise for rows; each channel's output byte is the integer mean over
the box, rounded half up: ``(sum + n // 2) // n`` for ``n`` texels. Every texel of the window
counts, so an object thinner than the sampling step (CartPole's 10 px pole in a 600 px frame,
a 1 px track line) keeps its share of the picture instead of appearing or vanishing as it
crosses sample positions.

The alpha channel of the result is zero: RGB frames are padded to RGBA for the encoder.

The GLSL pass evaluates the same formulas in float32 with a guard of ``1 / (4 * out_width)``
(nearest) or ``1 / (2 * out_width)`` (area's box edges): the exact quotients are multiples of
``1 / (2 * out_width)`` and ``1 / out_width``, so the guard never changes the floor of the exact
value and absorbs float rounding. The area pass sums exact integer bytes, so its only division
is the mean's, done as ``floor((sum + floor(n / 2) + 0.5) / n)``, half a texel away from every
rounding boundary.

A task may name a crop window of its own (`Preprocess.crop`, in the pixels of the frame size the
task renders, `Preprocess.frame_size`); `Preprocess.window` places it in whatever the device
captures (inside the device's own ``[capture] crop`` when it has one), so training, the numpy
reference and the device crop the same part of the picture.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

FILTERS = ("nearest", "area")
# Box taps per axis the area pass is compiled for when the source size is not known: 8 x 8 = 64
# samples, the GLES 2 profile's whole per-pass budget; it downsizes by up to 8x per axis (a
# 672 px window to 84 px).
AREA_DEFAULT_TAPS = (8, 8)
# The largest scale a window may be found drawn at again (device.crop_check.SCALES): the area
# pass gets the taps for its window this much larger when the profile's budget allows, so a
# window found rescaled still fits the pass. Taps beyond a texel's box are masked out, so the
# extra taps never change an output texel.
RESCALE_HEADROOM = 1.1


@dataclass(frozen=True)
class CropWindow:
    """A window of the source frame in pixels: left column, top row, width and height."""

    x: int
    y: int
    width: int
    height: int

    @classmethod
    def full(cls, frame_height: int, frame_width: int) -> CropWindow:
        return cls(0, 0, frame_width, frame_height)

    @classmethod
    def around(cls, cx: int, cy: int, width: int, height: int,
               frame_height: int, frame_width: int) -> CropWindow:
        """A window of the given size centred on (cx, cy), shifted to lie inside the frame."""
        width, height = min(width, frame_width), min(height, frame_height)
        x = min(max(cx - width // 2, 0), frame_width - width)
        y = min(max(cy - height // 2, 0), frame_height - height)
        return cls(x, y, width, height)

    def validate(self, frame_height: int, frame_width: int) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"crop = {self}: width and height must be >= 1")
        if self.x < 0 or self.y < 0 or self.x + self.width > frame_width \
                or self.y + self.height > frame_height:
            raise ValueError(f"crop = {self}: must lie inside the {frame_width}x{frame_height} "
                             "frame")

    def as_list(self) -> list[int]:
        """[x, y, width, height], as configs and manifests write it."""
        return [self.x, self.y, self.width, self.height]


def check_filter(name: str) -> str:
    """Return `name` if it is one of `FILTERS`, else raise naming the choices."""
    if name not in FILTERS:
        raise ValueError(f"filter = {name!r}: must be one of {', '.join(FILTERS)}")
    return name


@dataclass(frozen=True)
class Preprocess:
    """How a task's frames become encoder input: the filter and the task's crop window.

    `crop` is given in the pixels of a `frame_size` (height, width) frame, the size the task
    renders; both or neither are set.
    """

    filter: str = "nearest"
    crop: CropWindow | None = None
    frame_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        check_filter(self.filter)
        if (self.crop is None) != (self.frame_size is None):
            raise ValueError("preprocess: crop and frame_size go together (the crop is in the "
                             f"pixels of a frame_size frame); got crop = {self.crop}, "
                             f"frame_size = {self.frame_size}")
        if self.crop is not None:
            self.crop.validate(*self.frame_size)

    def window(self, frame_height: int, frame_width: int,
               outer: CropWindow | None = None) -> CropWindow:
        """The window of a (frame_height, frame_width) frame to resize.

        `outer` (the device's own crop, the whole frame by default) is where the task's frame
        lies; the task's crop is placed in it, scaled when `outer` is not `frame_size` (exact
        when it is, as in training).
        """
        base = outer or CropWindow.full(frame_height, frame_width)
        base.validate(frame_height, frame_width)
        if self.crop is None:
            return base
        fh, fw = self.frame_size
        c = self.crop
        if (base.height, base.width) == (fh, fw):
            return CropWindow(base.x + c.x, base.y + c.y, c.width, c.height)
        x0, x1 = c.x * base.width // fw, (c.x + c.width) * base.width // fw
        y0, y1 = c.y * base.height // fh, (c.y + c.height) * base.height // fh
        return CropWindow(base.x + x0, base.y + y0, max(x1 - x0, 1), max(y1 - y0, 1))

    def taps(self, out_height: int, out_width: int,
             headroom: float = 1.0) -> tuple[int, int]:
        """Source texels per axis (rows, columns) one output texel reads at most.

        Nearest reads one. Area reads a box of ``ceil(window / out)`` per axis, for the
        task's window when its size is known (times ``headroom``: a window drawn that much
        larger), else `AREA_DEFAULT_TAPS`.
        """
        if self.filter == "nearest":
            return (1, 1)
        if self.frame_size is None:
            return AREA_DEFAULT_TAPS
        w = self.window(*self.frame_size)
        rows, cols = round(w.height * headroom), round(w.width * headroom)
        return (-(-rows // out_height), -(-cols // out_width))

    def to_dict(self) -> dict[str, Any]:
        return {"filter": self.filter,
                "crop": None if self.crop is None else self.crop.as_list(),
                "frame_size": None if self.frame_size is None else list(self.frame_size)}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Preprocess:
        """The inverse of `to_dict`; None or {} (an older bundle or run) is nearest, no crop."""
        if not d:
            return cls()
        unknown = set(d) - {"filter", "crop", "frame_size", "taps"}
        if unknown:
            raise ValueError(f"preprocess: unknown keys {', '.join(sorted(unknown))}")
        crop, size = d.get("crop"), d.get("frame_size")
        if crop is not None and (len(crop) != 4 or not all(isinstance(v, int) for v in crop)):
            raise ValueError(f"preprocess.crop = {crop!r}: must be [x, y, width, height] "
                             "integers")
        if size is not None and (len(size) != 2 or not all(isinstance(v, int) for v in size)):
            raise ValueError(f"preprocess.frame_size = {size!r}: must be [height, width] "
                             "integers")
        return cls(d.get("filter", "nearest"), None if crop is None else CropWindow(*crop),
                   None if size is None else (size[0], size[1]))


def bundle_preprocess(manifest: dict[str, Any]) -> tuple[Preprocess, tuple[int, int]]:
    """A bundle manifest's preprocess and the taps per axis its pass was compiled for."""
    entry = manifest.get("preprocess")
    pre = Preprocess.from_dict(entry)
    taps = entry.get("taps") if entry else None
    return pre, (tuple(taps) if taps else (1, 1))


def fits_taps(window: CropWindow, out_height: int, out_width: int,
              taps: tuple[int, int]) -> bool:
    """Whether an area-filter window's boxes fit the `taps` a pass was compiled for."""
    need = (-(-window.height // out_height), -(-window.width // out_width))
    return need[0] <= taps[0] and need[1] <= taps[1]


def check_taps(window: CropWindow, out_height: int, out_width: int,
               taps: tuple[int, int]) -> None:
    """Refuse an area-filter window whose boxes exceed the `taps` a pass was compiled for."""
    need = (-(-window.height // out_height), -(-window.width // out_width))
    if not fits_taps(window, out_height, out_width, taps):
        raise ValueError(f"crop = {window}: the area filter to {out_width}x{out_height} needs "
                         f"{need[0]}x{need[1]} taps per texel; this bundle's pass has "
                         f"{taps[0]}x{taps[1]} (export it for this frame size, or crop less)")


def source_indices(length: int, offset: int, out_length: int) -> np.ndarray:
    """Source indices (int64) that each of `out_length` outputs reads along one axis (nearest)."""
    x = np.arange(out_length, dtype=np.int64)
    return offset + ((2 * x + 1) * length) // (2 * out_length)


def area_bounds(length: int, offset: int, out_length: int) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) int64 source bounds of each output's box along one axis (area filter)."""
    x = np.arange(out_length, dtype=np.int64)
    lo = (x * length) // out_length
    hi = np.maximum(((x + 1) * length) // out_length, lo + 1)
    return offset + lo, offset + hi


def area_resize(window: np.ndarray, out_height: int, out_width: int) -> np.ndarray:
    """Box means of an (h, w, c) uint8 window -> (out_height, out_width, c) uint8 (see above)."""
    h, w = window.shape[:2]
    rlo, rhi = area_bounds(h, 0, out_height)
    clo, chi = area_bounds(w, 0, out_width)
    # reduceat sums [lo[i], lo[i + 1]) and gives the single texel lo[i] where lo repeats: the
    # boxes above exactly, since hi[i] == lo[i + 1] or hi[i] == lo[i] + 1 == lo[i + 1] + 1.
    columns = np.add.reduceat(window, clo, axis=1, dtype=np.int32)  # <= 255 * w: no overflow
    total = np.add.reduceat(columns, rlo, axis=0, dtype=np.int64)
    n = ((rhi - rlo)[:, None] * (chi - clo)[None, :])[..., None]
    return ((total + n // 2) // n).astype(np.uint8)


def preprocess_frame(frame: np.ndarray, out_height: int, out_width: int,
                     crop: CropWindow | None = None, filter: str = "nearest") -> np.ndarray:
    """Resize a captured (H, W, 4) or (H, W, 3) uint8 frame to (out_height, out_width, 4) uint8.

    `crop` is the window to resize (the whole frame by default); see `Preprocess.window` for a
    task's crop placed in a captured frame.
    """
    check_frame(frame)
    check_filter(filter)
    h, w = frame.shape[:2]
    crop = crop or CropWindow.full(h, w)
    crop.validate(h, w)
    out = np.zeros((out_height, out_width, 4), dtype=np.uint8)
    if filter == "area":
        window = frame[crop.y:crop.y + crop.height, crop.x:crop.x + crop.width, :3]
        out[..., :3] = area_resize(window, out_height, out_width)
        return out
    rows = source_indices(crop.height, crop.y, out_height)
    cols = source_indices(crop.width, crop.x, out_width)
    out[..., :3] = frame[rows[:, None], cols[None, :], :3]
    return out


def check_frame(frame: np.ndarray) -> None:
    """Refuse anything but an (H, W, 3|4) uint8 frame, naming what was given."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 \
            or frame.shape[2] not in (3, 4):
        got = (f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray)
               else type(frame).__name__)
        raise ValueError(f"frame: expected uint8 (height, width, 3 or 4), got {got}")
