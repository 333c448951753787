"""The preprocess step: a captured RGBA8 frame of any size -> one RGBA texture of encoder input.

Defined once here and computed identically by the torch model (through these index arrays), the
numpy reference and the GLSL preprocess pass. It is a nearest-neighbour resize of a crop window
(the whole frame by default, or for example a fovea around the cursor): output column ``x`` reads
source column

    crop.x + floor((2 * x + 1) * crop.width / (2 * out_width))

(the source texel under the output texel's centre), and likewise for rows. The alpha channel of
the result is zero: RGB frames are padded to RGBA for the encoder.

The GLSL pass evaluates the same formula in float32 with a guard of ``1 / (4 * out_width)``: the
exact quotient is a multiple of ``1 / (2 * out_width)``, so the guard never changes the floor of
the exact value and absorbs float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def source_indices(length: int, offset: int, out_length: int) -> np.ndarray:
    """Source indices (int64) that each of `out_length` outputs reads along one axis."""
    x = np.arange(out_length, dtype=np.int64)
    return offset + ((2 * x + 1) * length) // (2 * out_length)


def preprocess_frame(frame: np.ndarray, out_height: int, out_width: int,
                     crop: CropWindow | None = None) -> np.ndarray:
    """Resize a captured (H, W, 4) or (H, W, 3) uint8 frame to (out_height, out_width, 4) uint8."""
    check_frame(frame)
    h, w = frame.shape[:2]
    crop = crop or CropWindow.full(h, w)
    crop.validate(h, w)
    rows = source_indices(crop.height, crop.y, out_height)
    cols = source_indices(crop.width, crop.x, out_width)
    out = np.zeros((out_height, out_width, 4), dtype=np.uint8)
    out[..., :3] = frame[rows[:, None], cols[None, :], :3]
    return out


def check_frame(frame: np.ndarray) -> None:
    """Refuse anything but an (H, W, 3|4) uint8 frame, naming what was given."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 \
            or frame.shape[2] not in (3, 4):
        got = (f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray)
               else type(frame).__name__)
        raise ValueError(f"frame: expected uint8 (height, width, 3 or 4), got {got}")
