"""UYVY <-> RGB (device.capture.colour): the V4L2 default rules, 75% colour bars, limited and
full range, round trips, and the fixed-point contract a shader will match."""

import numpy as np
import pytest

from device.capture import colour as c

# 75% colour bars as 8-bit Y'CbCr (ITU-R BT.801 / SMPTE EG 1 values): W Y C G M R B
BARS_601 = [(180, 128, 128), (162, 44, 142), (131, 156, 44), (112, 72, 58), (84, 184, 198),
            (65, 100, 212), (35, 212, 114)]
BARS_709 = [(180, 128, 128), (168, 44, 136), (145, 147, 44), (134, 63, 52), (63, 193, 204),
            (51, 109, 212), (28, 212, 120)]
# the same bars as R'G'B' on/off (75% of 255 = 191.25)
BARS_RGB = [(1, 1, 1), (1, 1, 0), (0, 1, 1), (0, 1, 0), (1, 0, 1), (1, 0, 0), (0, 0, 1)]
LIM_601 = c.Encoding("bt601", full_range=False)
LIM_709 = c.Encoding("bt709", full_range=False)


def uyvy_of(triples, repeat=2):
    """One row of UYVY: each (Y, Cb, Cr) as `repeat`/2 two-pixel groups of that colour."""
    return np.array([[b for y, u, v in triples for _ in range(repeat // 2) for b in (u, y, v, y)]],
                    np.uint8)


def test_the_defaults_resolve_as_videodev2_h_says():
    E = c.Encoding.from_v4l2
    # what tc358743 reports for UYVY: SMPTE170M, encoding and quantization left DEFAULT
    assert E(c.V4L2_COLORSPACE_SMPTE170M) == c.TC358743_UYVY == LIM_601
    assert E(c.V4L2_COLORSPACE_DEFAULT) == LIM_601  # unicam's node leaves it 0
    assert E(c.V4L2_COLORSPACE_SRGB) == LIM_601  # sRGB's Y'CbCr default is 601 limited
    assert E(c.V4L2_COLORSPACE_REC709) == LIM_709
    assert E(c.V4L2_COLORSPACE_DCI_P3) == LIM_709
    assert E(c.V4L2_COLORSPACE_JPEG) == c.Encoding("bt601", full_range=True)
    assert E(c.V4L2_COLORSPACE_BT2020) == c.Encoding("bt2020")
    assert E(c.V4L2_COLORSPACE_SMPTE240M) == c.Encoding("smpte240m")
    # explicit fields win over the colorspace's defaults
    assert E(c.V4L2_COLORSPACE_SMPTE170M, c.V4L2_YCBCR_ENC_709,
             c.V4L2_QUANTIZATION_FULL_RANGE) == c.Encoding("bt709", full_range=True)
    assert E(c.V4L2_COLORSPACE_REC709, c.V4L2_YCBCR_ENC_XV601) == LIM_601
    assert c.map_quantization_default(True, c.V4L2_COLORSPACE_BT2020) == (
        c.V4L2_QUANTIZATION_FULL_RANGE)  # R'G'B' is full range, BT.2020 too since 4.20
    with pytest.raises(ValueError, match="BT2020_CONST_LUM is not a matrix"):
        E(c.V4L2_COLORSPACE_BT2020, c.V4L2_YCBCR_ENC_BT2020_CONST_LUM)
    with pytest.raises(ValueError, match="quantization = 7"):
        E(c.V4L2_COLORSPACE_SMPTE170M, quantization=7)


@pytest.mark.parametrize("bars, colorspace", [(BARS_601, c.V4L2_COLORSPACE_SMPTE170M),
                                              (BARS_709, c.V4L2_COLORSPACE_REC709)])
def test_75_percent_bars_decode_to_75_percent_rgb(bars, colorspace):
    rgb = c.uyvy_to_rgb(uyvy_of(bars), colorspace)[0, ::2].astype(int)
    want = np.array(BARS_RGB) * 191.25
    # the table's values are themselves rounded: within 1.5 of 191.25 or of 0
    assert np.abs(rgb - want).max() <= 1.5, rgb


@pytest.mark.parametrize("bars, encoding", [(BARS_601, LIM_601), (BARS_709, LIM_709)])
def test_75_percent_rgb_encodes_to_the_bar_values(bars, encoding):
    frame = np.repeat(np.array(BARS_RGB, np.uint8)[None] * 191, 2, axis=1)  # (1, 14, 3)
    groups = c.rgb_to_uyvy(frame, encoding).reshape(7, 4).astype(int)
    got = groups[:, [1, 0, 2]]  # Y, Cb, Cr
    assert (groups[:, 1] == groups[:, 3]).all()
    assert np.abs(got - np.array(bars)).max() <= 1  # 191 is 0.749, not 0.75


def test_limited_and_full_range_read_the_same_bytes_differently():
    grey = uyvy_of([(16, 128, 128), (235, 128, 128), (0, 128, 128), (255, 128, 128),
                    (126, 128, 128)])
    lim = c.decode_uyvy(grey, LIM_601)[0, ::2, 0].tolist()
    full = c.decode_uyvy(grey, c.Encoding("bt601", full_range=True))[0, ::2, 0].tolist()
    assert lim == [0, 255, 0, 255, 128]  # 16..235; below black and above white clamp
    assert full == [16, 235, 0, 255, 126]
    # full-range chroma: Cr = 255 is R' = Y' + 1.402 * 127/255
    red = c.decode_uyvy(uyvy_of([(76, 85, 255)]), c.Encoding("bt601", full_range=True))
    assert red[0, 0].tolist() == [254, 0, 0]


def test_every_grey_survives_a_round_trip_exactly():
    for encoding in (LIM_601, LIM_709, c.Encoding("bt601", True), c.Encoding("bt709", True)):
        lo, hi = (0, 255) if encoding.full_range else (16, 235)
        ys = np.arange(lo, hi + 1)
        buf = uyvy_of([(int(y), 128, 128) for y in ys])
        rgb = c.decode_uyvy(buf, encoding)
        assert (rgb[..., 0] == rgb[..., 1]).all() and (rgb[..., 1] == rgb[..., 2]).all()
        assert (c.rgb_to_uyvy(rgb, encoding) == buf).all()
        grey = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, axis=2)
        back = c.rgb_to_uyvy(grey, encoding).reshape(256, 2)
        assert (back[:, 0][0::2] == 128).all() and (back[:, 0][1::2] == 128).all()  # U, V


@pytest.mark.parametrize("encoding", [LIM_601, LIM_709, c.Encoding("bt601", True),
                                      c.Encoding("bt2020"), c.Encoding("smpte240m", True)])
def test_rgb_round_trips_within_the_quantisation_step(encoding):
    rgb = np.random.default_rng(1).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    rgb[:, 1::2] = rgb[:, 0::2]  # pairs of one colour: 4:2:2 loses nothing else
    back = c.decode_uyvy(c.rgb_to_uyvy(rgb, encoding), encoding)
    err = np.abs(back.astype(int) - rgb)
    assert err.max() <= (1 if encoding.full_range else 2)  # limited: 219/224 codes for 256
    assert err.mean() < 0.6


def test_chroma_is_the_rounded_average_of_each_pair():
    frame = np.array([[[255, 0, 0], [0, 0, 255]]], np.uint8)  # red then blue
    u, y0, v, y1 = c.rgb_to_uyvy(frame, LIM_601)[0].tolist()
    solid = c.rgb_to_uyvy(np.array([[[255, 0, 0]] * 2 + [[0, 0, 255]] * 2], np.uint8))
    red, blue = solid[0, :4].tolist(), solid[0, 4:].tolist()
    assert (red[0], red[2], blue[0], blue[2]) == (90, 240, 240, 110)
    assert (y0, y1) == (red[1], blue[3]) == (81, 41)  # luma stays per pixel
    # Cb = 128 + 224 * (-0.16874 + 0.5) / 2 = 165.10, Cr = 128 + 224 * (0.5 - 0.08131) / 2
    # = 174.89: the mean of the pair, rounded once
    assert (u, v) == (165, 175) == ((red[0] + blue[0]) // 2, (red[2] + blue[2]) // 2)


def test_the_decoder_is_the_documented_fixed_point_formula():
    rng = np.random.default_rng(2)
    buf = rng.integers(0, 256, (8, 64), dtype=np.uint8)
    for encoding in (LIM_601, LIM_709, c.Encoding("bt709", True)):
        k = c.coefficients(encoding)
        g = buf.reshape(8, 16, 4).astype(np.int64)
        u, y0, v = g[..., 0] - 128, g[..., 1] - encoding.y_offset, g[..., 2] - 128
        r = np.clip(np.floor((k.cy * y0 + k.crv * v + 8192) / 16384), 0, 255)
        gg = np.clip(np.floor((k.cy * y0 - k.cgu * u - k.cgv * v + 8192) / 16384), 0, 255)
        b = np.clip(np.floor((k.cy * y0 + k.cbu * u + 8192) / 16384), 0, 255)
        rgb = c.decode_uyvy(buf, encoding)
        assert (rgb[:, 0::2, 0] == r).all() and (rgb[:, 0::2, 1] == gg).all()
        assert (rgb[:, 0::2, 2] == b).all()
        # and it agrees with the exact real-valued matrix to within one code
        kr, kb = c.MATRICES[encoding.matrix]
        ys, cs = (1.0, 1.0) if encoding.full_range else (255 / 219, 255 / 224)
        exact_r = ys * y0 + 2 * (1 - kr) * cs * v
        assert np.abs(np.clip(np.floor(exact_r + 0.5), 0, 255) - r).max() <= 1


def test_the_pinned_coefficients_and_their_float32_exactness():
    k = c.coefficients(LIM_601)  # a GLSL port pins these integers
    assert (k.cy, k.crv, k.cgu, k.cgv, k.cbu) == (19077, 26149, 6419, 13320, 33050)
    assert k.ky == (4207, 8260, 1604) and sum(k.ky) == 14071  # 219/255 * 2**14
    assert sum(k.ku) == sum(k.kv) == 0
    for m in c.MATRICES:
        for full in (False, True):
            k = c.coefficients(c.Encoding(m, full))
            decode = k.cy * 255 + max(k.crv, k.cbu) * 128 + (k.cgu + k.cgv) * 128 + 8192
            encode = 2 * 255 * max(sum(abs(x) for x in row) for row in (k.ku, k.kv)) + 16384
            assert max(decode, encode, 255 * sum(k.ky)) < 2 ** 24  # exact in float32


def test_shapes_and_types_are_checked():
    buf = uyvy_of(BARS_601)
    assert c.decode_uyvy(buf.reshape(1, 7 * 2, 2)).shape == (1, 14, 3)  # (H, W, 2) too
    assert (c.decode_uyvy(buf.reshape(1, 14, 2)) == c.decode_uyvy(buf)).all()
    with pytest.raises(ValueError, match="dtype int64: must be uint8"):
        c.decode_uyvy(buf.astype(np.int64))
    with pytest.raises(ValueError, match=r"shape \(1, 6\): expected \(H, W\*2\)"):
        c.decode_uyvy(buf[:, :6])
    with pytest.raises(ValueError, match="expected \\(H, W, 3\\) uint8 with W even"):
        c.rgb_to_uyvy(np.zeros((2, 3, 3), np.uint8))
    with pytest.raises(ValueError, match="matrix = 'bt470'"):
        c.Encoding("bt470")
