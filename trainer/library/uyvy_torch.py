"""UYVY (Y'CbCr 4:2:2) <-> RGB in torch, byte for byte as `device.capture.colour`.

Training that sees frames as the capture delivers them (4:2:2 chroma, limited range) runs the
same integer formulas as the numpy reference and the device's GLSL pass (`device.gl.uyvy`):
the coefficients come from `device.capture.colour.coefficients`, the arithmetic is int32, and
the shifts are arithmetic (floor), so every byte equals numpy's on any device torch runs on.
Leading batch dimensions are kept: (..., H, W*2) UYVY <-> (..., H, W, 3) RGB.
"""

from __future__ import annotations

import torch

from device.capture.colour import SHIFT, TC358743_UYVY, Encoding, coefficients


def _check_uyvy(buf: torch.Tensor) -> torch.Tensor:
    if buf.dtype != torch.uint8:
        raise ValueError(f"UYVY tensor dtype {buf.dtype}: must be torch.uint8")
    if buf.dim() < 2 or buf.shape[-1] % 4 or buf.shape[-1] == 0:
        raise ValueError(f"UYVY tensor shape {tuple(buf.shape)}: expected (..., H, W*2) with "
                         "W even")
    return buf


def decode_uyvy(buf: torch.Tensor, encoding: Encoding = TC358743_UYVY) -> torch.Tensor:
    """RGB (..., H, W, 3) uint8 of a UYVY tensor (..., H, W*2) uint8, equal byte for byte to
    `device.capture.colour.decode_uyvy` of the same bytes."""
    raw = _check_uyvy(buf).to(torch.int32)
    *lead, h, w2 = raw.shape
    groups = raw.reshape(*lead, h, w2 // 4, 4)
    u = groups[..., 0] - 128
    v = groups[..., 2] - 128
    y = groups[..., 1::2] - encoding.y_offset  # (..., H, W/2, 2): Y0, Y1
    c = coefficients(encoding)
    luma = c.cy * y + (1 << (SHIFT - 1))
    r = luma + (c.crv * v).unsqueeze(-1)
    g = luma - (c.cgu * u + c.cgv * v).unsqueeze(-1)
    b = luma + (c.cbu * u).unsqueeze(-1)
    rgb = torch.bitwise_right_shift(torch.stack([r, g, b], dim=-1), SHIFT)  # floor
    return rgb.clamp_(0, 255).to(torch.uint8).reshape(*lead, h, w2 // 2, 3)


def _dot(px: torch.Tensor, k: tuple[int, int, int]) -> torch.Tensor:
    return px[..., 0] * k[0] + px[..., 1] * k[1] + px[..., 2] * k[2]


def rgb_to_uyvy(rgb: torch.Tensor, encoding: Encoding = TC358743_UYVY) -> torch.Tensor:
    """A UYVY tensor (..., H, W*2) uint8 of RGB (..., H, W, 3) uint8 (W even), equal byte for
    byte to `device.capture.colour.rgb_to_uyvy`."""
    if rgb.dtype != torch.uint8 or rgb.dim() < 3 or rgb.shape[-1] != 3 or rgb.shape[-2] % 2:
        raise ValueError(f"RGB tensor {tuple(rgb.shape)} {rgb.dtype}: expected (..., H, W, 3) "
                         "uint8 with W even")
    c = coefficients(encoding)
    px = rgb.to(torch.int32)
    *lead, h, w, _ = px.shape
    y = torch.bitwise_right_shift(_dot(px, c.ky) + (1 << (SHIFT - 1)), SHIFT)
    y = (y + encoding.y_offset).clamp_(0, 255)
    pairs = px.reshape(*lead, h, w // 2, 2, 3).sum(dim=-2, dtype=torch.int32)
    u = torch.bitwise_right_shift(_dot(pairs, c.ku) + (1 << SHIFT), SHIFT + 1)
    v = torch.bitwise_right_shift(_dot(pairs, c.kv) + (1 << SHIFT), SHIFT + 1)
    out = torch.stack([(u + 128).clamp_(0, 255), y[..., 0::2], (v + 128).clamp_(0, 255),
                       y[..., 1::2]], dim=-1)
    return out.to(torch.uint8).reshape(*lead, h, w * 2)


def through_uyvy(rgb: torch.Tensor, encoding: Encoding = TC358743_UYVY) -> torch.Tensor:
    """RGB (..., H, W, 3) uint8 as the capture delivers it: encoded to UYVY (4:2:2 chroma, the
    encoding's range) and decoded back, as `device.capture.emulated` does with
    ``wire_format="UYVY"``."""
    return decode_uyvy(rgb_to_uyvy(rgb, encoding), encoding)
