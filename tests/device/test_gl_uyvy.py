"""The UYVY -> RGB pass on a real driver (Mesa llvmpipe in CI) against `decode_uyvy`, byte for
byte, for every matrix and range; and through the executor into the encoder's stack."""

import asyncio

import numpy as np
import pytest

from device.capture.colour import (
    V4L2_COLORSPACE_REC709,
    V4L2_COLORSPACE_SMPTE170M,
    V4L2_QUANTIZATION_FULL_RANGE,
    Encoding,
    decode_uyvy,
    rgb_to_uyvy,
    uyvy_to_rgb,
)
from device.capture.source import TestPattern
from device.gl.executor import GLExecutor
from device.gl.uyvy import UYVYConverter, check_exact, check_uyvy, uyvy_pass
from shaders import glsl
from shaders.compiler import compile_encoder
from shaders.preprocess import CropWindow, Preprocess, preprocess_frame
from shaders.spec import PRESETS
from shaders.weights import random_weights

ENCODINGS = [Encoding(m, full) for m in ("bt601", "bt709") for full in (False, True)]
IDS = [f"{e.matrix}-{'full' if e.full_range else 'limited'}" for e in ENCODINGS]


def every_uyvy_group() -> np.ndarray:
    """Every (U, V) pair once, with Y0 and Y1 spread over 0..255 (a 512 x 256 frame): the
    extremes of every formula, both clamps of each channel included."""
    u, v = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    y0 = (u * 7 + v * 13) % 256  # every Y value appears with many chroma pairs
    y1 = 255 - y0
    return np.stack([u, y0, v, y1], axis=-1).astype(np.uint8).reshape(256, 256 * 4)


@pytest.mark.parametrize("encoding", ENCODINGS, ids=IDS)
def test_random_frames_match_decode_uyvy_exactly(egl_context, encoding):
    rng = np.random.default_rng(ENCODINGS.index(encoding))
    with UYVYConverter(encoding, context=egl_context) as conv:
        for h, w in ((1, 2), (37, 62), (120, 160)):
            buf = rng.integers(0, 256, (h, 2 * w), np.uint8)
            np.testing.assert_array_equal(conv.to_rgb(buf), decode_uyvy(buf, encoding))


@pytest.mark.parametrize("encoding", ENCODINGS, ids=IDS)
def test_every_chroma_pair_and_luma_matches_exactly(egl_context, encoding):
    buf = every_uyvy_group()
    want = decode_uyvy(buf, encoding)
    with UYVYConverter(encoding, context=egl_context) as conv:
        conv.convert(buf)
        rgba = conv.read_rgba()
    np.testing.assert_array_equal(rgba[..., :3], want)
    assert (rgba[..., 3] == 255).all()
    # The sweep reaches both clamps of every channel: the clamp is exercised, not just passed.
    assert (want == 0).any(axis=(0, 1)).all() and (want == 255).any(axis=(0, 1)).all()


@pytest.mark.parametrize("encoding", ENCODINGS, ids=IDS)
def test_colour_bars_round_trip_as_the_cpu_does(egl_context, encoding):
    bars = TestPattern(640, 480).image
    buf = rgb_to_uyvy(bars, encoding)
    with UYVYConverter(encoding, context=egl_context) as conv:
        got = conv.to_rgb(buf)
    np.testing.assert_array_equal(got, decode_uyvy(buf, encoding))
    # and the round trip lands within a code value or two of the bars (4:2:2 edges aside)
    interior = np.abs(got[:300, 8:-8].astype(int) - bars[:300, 8:-8].astype(int))
    assert np.percentile(interior, 99) <= 2


def test_the_v4l2_fields_pick_the_matrix_and_range(egl_context):
    buf = np.random.default_rng(3).integers(0, 256, (16, 64), np.uint8)
    for fields in ((V4L2_COLORSPACE_SMPTE170M, 0, 0),  # the TC358743: BT.601 limited
                   (V4L2_COLORSPACE_REC709, 0, 0),
                   (V4L2_COLORSPACE_REC709, 0, V4L2_QUANTIZATION_FULL_RANGE)):
        with UYVYConverter(Encoding.from_v4l2(*fields), context=egl_context) as conv:
            np.testing.assert_array_equal(conv.to_rgb(buf), uyvy_to_rgb(buf, *fields))


def test_the_four_encodings_really_differ(egl_context):
    """Guards the tests above against a pass that ignores its encoding."""
    buf = every_uyvy_group()
    outs = []
    for encoding in ENCODINGS:
        with UYVYConverter(encoding, context=egl_context) as conv:
            outs.append(conv.to_rgb(buf))
    for i in range(len(outs)):
        for j in range(i + 1, len(outs)):
            assert not np.array_equal(outs[i], outs[j])


def test_gles3_dialect_matches_too(egl_context_es3):
    enc = Encoding("bt709", False)
    buf = every_uyvy_group()
    with UYVYConverter(enc, context=egl_context_es3, glsl_version="300 es") as conv:
        np.testing.assert_array_equal(conv.to_rgb(buf), decode_uyvy(buf, enc))


def test_constant_scale_rounding_matches_too(egl_context):
    buf = every_uyvy_group()
    with UYVYConverter(context=egl_context, rounding="constant-scale") as conv:
        np.testing.assert_array_equal(conv.to_rgb(buf), decode_uyvy(buf))


def test_every_encoding_stays_within_exact_float_range():
    for matrix in ("bt601", "bt709", "bt2020", "smpte240m"):
        for full in (False, True):
            check_exact(Encoding(matrix, full))
            assert "INV_SCALE" in uyvy_pass(glsl.Dialect("100"), Encoding(matrix, full))


def test_bad_buffers_are_refused():
    with pytest.raises(ValueError, match="dtype"):
        check_uyvy(np.zeros((4, 8), np.uint16))
    with pytest.raises(ValueError, match="W even"):
        check_uyvy(np.zeros((4, 6), np.uint8))  # 3 pixels
    assert check_uyvy(np.zeros((4, 8, 2), np.uint8)).shape == (4, 16)


SPEC = PRESETS["miniconv-4"]


@pytest.mark.parametrize("filter", ["nearest", "area"])
def test_executor_preprocesses_the_gpu_decoded_frame_as_the_cpu_decoded_one(egl_context,
                                                                             filter):
    """push_uyvy == push_frame(decode_uyvy(...)) on GL, and the stack frame equals numpy's."""
    rng = np.random.default_rng(11)
    weights = random_weights(SPEC, rng)
    enc = Encoding("bt709", False)
    pre = Preprocess(filter)
    bundle = compile_encoder(SPEC, weights, "llvmpipe", preprocess=pre)
    frames = [rgb_to_uyvy(rng.integers(0, 256, (240, 320, 3), np.uint8), enc)
              for _ in range(3)]
    crop = CropWindow(10, 20, 300, 200)
    with GLExecutor(bundle, context=egl_context) as gl:
        ours = [gl.push_uyvy(f, enc, crop) for f in frames]
        stack_gpu = gl.read_stack_frame(SPEC.frame_stack - 1)
        gl.reset()
        theirs = [gl.push_frame(decode_uyvy(f, enc), crop) for f in frames]
        stack_cpu = gl.read_stack_frame(SPEC.frame_stack - 1)
        # A plain RGB frame after a UYVY one still goes through the old path unchanged.
        gl.reset()
        small = decode_uyvy(frames[0], enc)[:100, :120]
        gl.push_frame(small)
        stack_small = gl.read_stack_frame(SPEC.frame_stack - 1)
    np.testing.assert_array_equal(stack_small, preprocess_frame(
        small, SPEC.height, SPEC.width, pre.window(100, 120, None), filter))
    np.testing.assert_array_equal(np.stack(ours), np.stack(theirs))
    np.testing.assert_array_equal(stack_gpu, stack_cpu)
    window = pre.window(240, 320, crop)
    want = preprocess_frame(decode_uyvy(frames[-1], enc), SPEC.height, SPEC.width, window,
                            filter)
    np.testing.assert_array_equal(stack_gpu, want)


def test_emulated_uyvy_source_gives_the_device_the_frames_it_would_decode(egl_context):
    """'trained == deployed' for colour: the emulated source's decoded frames (what training
    sees) encode exactly as the device's GPU conversion of the same bus bytes."""
    from device.capture.emulated import EmulatedDisplayPort
    from device.capture.source import DisplayMode

    rng = np.random.default_rng(12)
    weights = random_weights(SPEC, rng)
    bundle = compile_encoder(SPEC, weights, "llvmpipe")
    src = EmulatedDisplayPort(TestPattern(320, 240), DisplayMode(320, 240), realtime=False,
                              wire_format="UYVY")
    frame = asyncio.run(src.next_frame()).pixels
    with GLExecutor(bundle, context=egl_context) as gl:
        deployed = gl.push_uyvy(src.last_uyvy)
        gl.reset()
        trained = gl.push_frame(frame)
    np.testing.assert_array_equal(deployed, trained)
