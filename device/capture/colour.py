"""UYVY (Y'CbCr 4:2:2) to RGB and back, in integer arithmetic a shader can match byte for byte.

The capture path delivers ``V4L2_PIX_FMT_UYVY`` (see :mod:`device.capture.csi_model`): each
2-pixel group is four bytes ``U Y0 V Y1``, the two pixels sharing one Cb (U) and one Cr (V).
How to turn that into R'G'B' is named by the V4L2 format's ``colorspace``, ``ycbcr_enc`` and
``quantization`` fields; where a field is DEFAULT it is resolved as ``include/uapi/linux/
videodev2.h`` does (:func:`map_ycbcr_enc_default`, :func:`map_quantization_default`). A
TC358743 on Linux 6.12 always sends BT.601 limited range (``tc358743_set_csi_color_space``
selects MASK_VOUT_COLOR_601_YCBCR_LIMITED and ``tc358743_g_colorspace`` reports SMPTE170M), so
the defaults here are that.

**The arithmetic, exactly** (S = :data:`SHIFT` = 14; every coefficient is an integer from
:func:`coefficients`, rounded once as ``floor(x * 2**S + 0.5)``, so a shader uses the same
integers, not floats recomputed on the GPU):

Decoding, per pixel, with ``Y`` its own luma and ``U``, ``V`` its pair's chroma (replicated, not
interpolated)::

    y = Y - y_offset            (16 limited, 0 full)
    u = U - 128;  v = V - 128
    R = clamp(floor((cy*y            + crv*v + 2**(S-1)) / 2**S), 0, 255)
    G = clamp(floor((cy*y - cgu*u    - cgv*v + 2**(S-1)) / 2**S), 0, 255)
    B = clamp(floor((cy*y + cbu*u            + 2**(S-1)) / 2**S), 0, 255)

Encoding (:func:`rgb_to_uyvy`, what the emulated source sends so training sees the capture's
stream), with the two pixels' R'G'B' summed for the chroma (the 4:2:2 average, rounded once)::

    Y  = clamp(floor((kyr*R + kyg*G + kyb*B + 2**(S-1)) / 2**S) + y_offset, 0, 255)
    Cb = clamp(floor((kur*(R0+R1) + kug*(G0+G1) + kub*(B0+B1) + 2**S) / 2**(S+1)) + 128, 0, 255)
    Cr = clamp(floor((kvr*(R0+R1) + kvg*(G0+G1) + kvb*(B0+B1) + 2**S) / 2**(S+1)) + 128, 0, 255)

(the luma row sums to the luma scale and each chroma row to 0, so greys give exactly 128).
Every intermediate is an integer of magnitude below 2**24, so IEEE single precision (GLSL
``highp float``) holds it exactly; dividing by a power of two is exact and ``floor`` of it is
the arithmetic shift numpy does here. A GLSL version reads the UYVY buffer as an RGBA8 texture
of width W/2 (``r,g,b,a = U,Y0,V,Y1``), recovers the bytes as ``floor(t * 255.0 + 0.5)``, and
applies the formulas above.

Full range follows JFIF: Y' in [0, 1] is 0..255 and Cb', Cr' in [-0.5, 0.5] are
``128 + 255 * c``; limited range maps Y' to 16..235 and Cb', Cr' to 16..240 (``128 + 224 * c``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# enum v4l2_colorspace (include/uapi/linux/videodev2.h)
V4L2_COLORSPACE_DEFAULT = 0
V4L2_COLORSPACE_SMPTE170M = 1
V4L2_COLORSPACE_SMPTE240M = 2
V4L2_COLORSPACE_REC709 = 3
V4L2_COLORSPACE_BT878 = 4
V4L2_COLORSPACE_470_SYSTEM_M = 5
V4L2_COLORSPACE_470_SYSTEM_BG = 6
V4L2_COLORSPACE_JPEG = 7
V4L2_COLORSPACE_SRGB = 8
V4L2_COLORSPACE_OPRGB = 9
V4L2_COLORSPACE_BT2020 = 10
V4L2_COLORSPACE_RAW = 11
V4L2_COLORSPACE_DCI_P3 = 12
# enum v4l2_ycbcr_encoding
V4L2_YCBCR_ENC_DEFAULT = 0
V4L2_YCBCR_ENC_601 = 1
V4L2_YCBCR_ENC_709 = 2
V4L2_YCBCR_ENC_XV601 = 3
V4L2_YCBCR_ENC_XV709 = 4
V4L2_YCBCR_ENC_SYCC = 5
V4L2_YCBCR_ENC_BT2020 = 6
V4L2_YCBCR_ENC_BT2020_CONST_LUM = 7
V4L2_YCBCR_ENC_SMPTE240M = 8
# enum v4l2_quantization
V4L2_QUANTIZATION_DEFAULT = 0
V4L2_QUANTIZATION_FULL_RANGE = 1
V4L2_QUANTIZATION_LIM_RANGE = 2

#: Fixed-point fraction bits of every coefficient.
SHIFT = 14

#: (Kr, Kb) of each Y'CbCr matrix; Kg = 1 - Kr - Kb.
MATRICES = {
    "bt601": (0.299, 0.114),  # ITU-R BT.601 / SMPTE 170M
    "bt709": (0.2126, 0.0722),  # ITU-R BT.709
    "bt2020": (0.2627, 0.0593),  # ITU-R BT.2020 non-constant luminance
    "smpte240m": (0.212, 0.087),  # SMPTE 240M
}
_ENCODING_MATRIX = {
    V4L2_YCBCR_ENC_601: "bt601", V4L2_YCBCR_ENC_XV601: "bt601", V4L2_YCBCR_ENC_SYCC: "bt601",
    V4L2_YCBCR_ENC_709: "bt709", V4L2_YCBCR_ENC_XV709: "bt709",
    V4L2_YCBCR_ENC_BT2020: "bt2020", V4L2_YCBCR_ENC_SMPTE240M: "smpte240m",
}


def map_ycbcr_enc_default(colorspace: int) -> int:
    """V4L2_MAP_YCBCR_ENC_DEFAULT(colsp) of videodev2.h: 709 for REC709 and DCI_P3, BT2020 for
    BT2020, SMPTE240M for SMPTE240M, 601 for every other colorspace (DEFAULT included)."""
    if colorspace in (V4L2_COLORSPACE_REC709, V4L2_COLORSPACE_DCI_P3):
        return V4L2_YCBCR_ENC_709
    if colorspace == V4L2_COLORSPACE_BT2020:
        return V4L2_YCBCR_ENC_BT2020
    if colorspace == V4L2_COLORSPACE_SMPTE240M:
        return V4L2_YCBCR_ENC_SMPTE240M
    return V4L2_YCBCR_ENC_601


def map_quantization_default(is_rgb_or_hsv: bool, colorspace: int,
                             ycbcr_enc: int = V4L2_YCBCR_ENC_DEFAULT) -> int:
    """V4L2_MAP_QUANTIZATION_DEFAULT(is_rgb_or_hsv, colsp, ycbcr_enc) of videodev2.h (since
    Linux 4.20 the encoding is unused): full range for R'G'B' and for the JPEG colorspace,
    limited range for any other Y'CbCr."""
    del ycbcr_enc  # kept in the macro "for backwards compatibility" only
    if is_rgb_or_hsv or colorspace == V4L2_COLORSPACE_JPEG:
        return V4L2_QUANTIZATION_FULL_RANGE
    return V4L2_QUANTIZATION_LIM_RANGE


@dataclass(frozen=True)
class Encoding:
    """How Y'CbCr bytes map to R'G'B': the matrix (a key of MATRICES) and the range."""

    matrix: str = "bt601"
    full_range: bool = False

    def __post_init__(self) -> None:
        if self.matrix not in MATRICES:
            raise ValueError(f"matrix = {self.matrix!r}: one of {', '.join(MATRICES)}")

    @classmethod
    def from_v4l2(cls, colorspace: int = V4L2_COLORSPACE_SMPTE170M,
                  ycbcr_enc: int = V4L2_YCBCR_ENC_DEFAULT,
                  quantization: int = V4L2_QUANTIZATION_DEFAULT) -> Encoding:
        """The encoding a V4L2 Y'CbCr format's fields name, DEFAULTs resolved as videodev2.h
        resolves them."""
        if ycbcr_enc == V4L2_YCBCR_ENC_DEFAULT:
            ycbcr_enc = map_ycbcr_enc_default(colorspace)
        if ycbcr_enc not in _ENCODING_MATRIX:
            raise ValueError(f"ycbcr_enc = {ycbcr_enc}: no matrix conversion for it "
                             "(BT2020_CONST_LUM is not a matrix; HSV is not Y'CbCr)")
        if quantization == V4L2_QUANTIZATION_DEFAULT:
            quantization = map_quantization_default(False, colorspace, ycbcr_enc)
        if quantization not in (V4L2_QUANTIZATION_FULL_RANGE, V4L2_QUANTIZATION_LIM_RANGE):
            raise ValueError(f"quantization = {quantization}: 0 (default), 1 (full) or 2 "
                             "(limited)")
        return cls(_ENCODING_MATRIX[ycbcr_enc], quantization == V4L2_QUANTIZATION_FULL_RANGE)

    @property
    def y_offset(self) -> int:
        return 0 if self.full_range else 16


#: What a TC358743 sends in UYVY (BT.601, limited range).
TC358743_UYVY = Encoding("bt601", full_range=False)


@dataclass(frozen=True)
class Coefficients:
    """The fixed-point integers (scaled by 2**SHIFT) of one encoding, both directions."""

    cy: int  # decode: luma scale
    crv: int  # decode: Cr -> R
    cgu: int  # decode: Cb -> G (subtracted)
    cgv: int  # decode: Cr -> G (subtracted)
    cbu: int  # decode: Cb -> B
    ky: tuple[int, int, int]  # encode: R, G, B -> Y
    ku: tuple[int, int, int]  # encode: R, G, B -> Cb
    kv: tuple[int, int, int]  # encode: R, G, B -> Cr


def _fixed(x: float) -> int:
    return int(np.floor(x * (1 << SHIFT) + 0.5))


def coefficients(encoding: Encoding = TC358743_UYVY) -> Coefficients:
    """The integer coefficients of `encoding` (see the module's formulas)."""
    kr, kb = MATRICES[encoding.matrix]
    kg = 1.0 - kr - kb
    y_span, c_span = (255.0, 255.0) if encoding.full_range else (219.0, 224.0)
    ys, cs = 255.0 / y_span, 255.0 / c_span  # code units -> R'G'B' code units
    decode = dict(cy=_fixed(ys), crv=_fixed(2 * (1 - kr) * cs),
                  cgu=_fixed(2 * kb * (1 - kb) / kg * cs), cgv=_fixed(2 * kr * (1 - kr) / kg * cs),
                  cbu=_fixed(2 * (1 - kb) * cs))
    yr, yb = _fixed(kr / ys), _fixed(kb / ys)
    ky = (yr, _fixed(1.0 / ys) - yr - yb, yb)  # the row sums to the luma scale exactly
    ur = _fixed(-kr / (2 * (1 - kb)) / cs)
    ub = _fixed(0.5 / cs)
    vr = _fixed(0.5 / cs)
    vb = _fixed(-kb / (2 * (1 - kr)) / cs)
    ku = (ur, -ur - ub, ub)  # chroma rows sum to 0: greys give exactly 128
    kv = (vr, -vr - vb, vb)
    return Coefficients(ky=ky, ku=ku, kv=kv, **decode)


def _as_uyvy(buf: np.ndarray) -> np.ndarray:
    buf = np.asarray(buf)
    if buf.dtype != np.uint8:
        raise ValueError(f"UYVY buffer dtype {buf.dtype}: must be uint8")
    if buf.ndim == 3 and buf.shape[2] == 2:
        buf = buf.reshape(buf.shape[0], buf.shape[1] * 2)
    if buf.ndim != 2 or buf.shape[1] % 4:
        raise ValueError(f"UYVY buffer shape {buf.shape}: expected (H, W*2) or (H, W, 2) "
                         "with W even")
    return buf


def decode_uyvy(buf: np.ndarray, encoding: Encoding = TC358743_UYVY) -> np.ndarray:
    """RGB (H, W, 3) uint8 from a UYVY buffer (H, W*2) or (H, W, 2), by the formulas above."""
    raw = _as_uyvy(buf).astype(np.int32)
    h, w2 = raw.shape
    groups = raw.reshape(h, w2 // 4, 4)
    u = groups[..., 0] - 128
    v = groups[..., 2] - 128
    y = groups[..., [1, 3]] - encoding.y_offset  # (H, W/2, 2): both pixels of each group
    c = coefficients(encoding)
    half = 1 << (SHIFT - 1)
    luma = c.cy * y + half
    r = luma + (c.crv * v)[..., None]
    g = luma - (c.cgu * u + c.cgv * v)[..., None]
    b = luma + (c.cbu * u)[..., None]
    rgb = np.stack([r, g, b], axis=-1) >> SHIFT  # arithmetic shift: floor
    return np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w2 // 2, 3)


def uyvy_to_rgb(buf: np.ndarray, colorspace: int = V4L2_COLORSPACE_SMPTE170M,
                ycbcr_enc: int = V4L2_YCBCR_ENC_DEFAULT,
                quantization: int = V4L2_QUANTIZATION_DEFAULT) -> np.ndarray:
    """RGB (H, W, 3) uint8 from a UYVY buffer, decoded as the V4L2 format's ``colorspace``,
    ``ycbcr_enc`` and ``quantization`` fields say (DEFAULTs resolved as videodev2.h does)."""
    return decode_uyvy(buf, Encoding.from_v4l2(colorspace, ycbcr_enc, quantization))


def rgb_to_uyvy(rgb: np.ndarray, encoding: Encoding = TC358743_UYVY) -> np.ndarray:
    """A UYVY buffer (H, W*2) uint8 of an (H, W, 3) uint8 RGB frame (W even): luma per pixel,
    chroma the rounded average of each pixel pair, by the formulas above."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] % 2:
        raise ValueError(f"RGB frame {rgb.shape} {rgb.dtype}: expected (H, W, 3) uint8 with W "
                         "even")
    c = coefficients(encoding)
    px = rgb.astype(np.int32)
    y = (px @ np.array(c.ky, np.int32) + (1 << (SHIFT - 1))) >> SHIFT
    y = np.clip(y + encoding.y_offset, 0, 255)
    h, w = rgb.shape[:2]
    pairs = px.reshape(h, w // 2, 2, 3).sum(axis=2)  # R0+R1, G0+G1, B0+B1
    u = (pairs @ np.array(c.ku, np.int32) + (1 << SHIFT)) >> (SHIFT + 1)
    v = (pairs @ np.array(c.kv, np.int32) + (1 << SHIFT)) >> (SHIFT + 1)
    out = np.empty((h, w // 2, 4), np.uint8)
    out[..., 0] = np.clip(u + 128, 0, 255)
    out[..., 1] = y[:, 0::2]
    out[..., 2] = np.clip(v + 128, 0, 255)
    out[..., 3] = y[:, 1::2]
    return out.reshape(h, w * 2)
