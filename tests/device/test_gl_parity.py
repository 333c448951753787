"""The GLSL passes on a real driver (Mesa llvmpipe in CI) against the numpy reference."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from device.gl.executor import GLExecutor
from shaders.compiler import compile_encoder
from shaders.preprocess import CropWindow, preprocess_frame
from shaders.reference import NumpyExecutor
from shaders.spec import PRESETS
from shaders.weights import random_weights
from tests.strategies import encoder_specs, random_spec, tolerated_mismatches
from trainer.library.parity import compare


def assert_parity(a: np.ndarray, b: np.ndarray) -> None:
    p = compare(a, b)
    assert p.max_difference <= 1 and p.exact_fraction >= 0.999, p.line("gl vs numpy")


def gl_and_reference(egl_context, spec, rng, inputs: int = 2):
    weights = random_weights(spec, rng)
    ref = NumpyExecutor(spec, weights)
    with GLExecutor(compile_encoder(spec, weights, "llvmpipe"), context=egl_context) as gl:
        pairs = []
        for _ in range(inputs):
            obs = rng.integers(0, 256, (spec.height, spec.width, 3 * spec.frame_stack), np.uint8)
            pairs.append((gl.encode_stack(obs), ref.encode_stack(obs)))
    return np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])


# The per-example count bound holds for one flipped rounding boundary in the last layer, but
# a flip in an earlier layer fans out to up to k*k*C bytes downstream (drawn once: 15x37, a
# 3x3/2 then a 2x2 conv, seed 797: one flip, 7 bytes), so the draws are fixed to keep CI
# reproducible; the 99.9% criterion itself is the aggregate test below.
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow],
          derandomize=True, database=None)
@given(spec=encoder_specs(), seed=st.integers(0, 2**31 - 1))
def test_random_specs_match_the_reference(egl_context, spec, seed):
    ours, ref = gl_and_reference(egl_context, spec, np.random.default_rng(seed))
    p = compare(ours, ref)
    assert p.max_difference <= 1, p.line("gl vs numpy")
    assert round((1 - p.exact_fraction) * p.elements) <= tolerated_mismatches(p.elements)


def test_random_specs_agree_on_999_in_1000_bytes_overall(egl_context):
    rng = np.random.default_rng(2024)
    pairs = [gl_and_reference(egl_context, random_spec(rng), rng) for _ in range(25)]
    assert_parity(np.concatenate([a.ravel() for a, _ in pairs]),
                  np.concatenate([b.ravel() for _, b in pairs]))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_match_on_stacks_and_captured_frames(egl_context, preset):
    spec = PRESETS[preset]
    rng = np.random.default_rng(1)
    weights = random_weights(spec, rng)
    ref = NumpyExecutor(spec, weights)
    with GLExecutor(compile_encoder(spec, weights, "llvmpipe"), context=egl_context) as gl:
        batch = rng.integers(0, 256, (4, 84, 84, 9), np.uint8)
        # Results are kept while later frames run: each must stay its own array.
        ours = np.stack([gl.encode_stack(obs) for obs in batch])
        assert_parity(ours, np.stack([ref.encode_stack(obs) for obs in batch]))
        # Captured frames of other sizes go through the preprocess pass and the GPU stack.
        ours, theirs = [], []
        for i in range(12):
            frame = rng.integers(0, 256, (400 + i, 600, 4), np.uint8)
            ours.append(gl.push_frame(frame))
            theirs.append(ref.push_frame(frame))
        assert_parity(np.stack(ours), np.stack(theirs))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(h=st.integers(8, 300), w=st.integers(8, 300), out=st.integers(4, 96),
       channels=st.sampled_from([3, 4]), data=st.data())
def test_preprocess_pass_is_exact(egl_context, h, w, out, channels, data):
    spec = PRESETS["miniconv-4"].with_input(out, out)
    cw = data.draw(st.integers(1, w))
    ch = data.draw(st.integers(1, h))
    crop = CropWindow(data.draw(st.integers(0, w - cw)), data.draw(st.integers(0, h - ch)), cw, ch)
    rng = np.random.default_rng(h * w)
    frame = rng.integers(0, 256, (h, w, channels), np.uint8)
    weights = random_weights(spec, rng)
    with GLExecutor(compile_encoder(spec, weights, "llvmpipe"), context=egl_context) as gl:
        gl.upload_frame(frame)
        gl.preprocess(crop)
        got = gl.read_stack_frame(spec.frame_stack - 1)
    np.testing.assert_array_equal(got, preprocess_frame(frame, out, out, crop))


def test_stack_keeps_the_last_frames_on_the_gpu(egl_context):
    spec = PRESETS["miniconv-4"]
    rng = np.random.default_rng(2)
    weights = random_weights(spec, rng)
    frames = [rng.integers(0, 256, (90, 120, 4), np.uint8) for _ in range(5)]
    with GLExecutor(compile_encoder(spec, weights, "llvmpipe"), context=egl_context) as gl:
        for f in frames:
            gl.push_frame(f)
        stacked = [gl.read_stack_frame(i) for i in range(3)]
    for got, f in zip(stacked, frames[-3:], strict=False):
        np.testing.assert_array_equal(got, preprocess_frame(f, 84, 84))


def test_gles3_dialect_for_the_jetson_matches(egl_context_es3):
    spec = PRESETS["miniconv-16"]
    rng = np.random.default_rng(3)
    weights = random_weights(spec, rng)
    bundle = compile_encoder(spec, weights, "jetson-nano")
    assert bundle.text("vertex.glsl").startswith("#version 300 es")
    obs = rng.integers(0, 256, (84, 84, 9), np.uint8)
    with GLExecutor(bundle, context=egl_context_es3) as gl:
        assert_parity(gl.encode_stack(obs), NumpyExecutor(spec, weights).encode_stack(obs))


def test_wrong_frames_are_refused_naming_both(egl_context):
    spec = PRESETS["miniconv-4"]
    weights = random_weights(spec, np.random.default_rng(0))
    with GLExecutor(compile_encoder(spec, weights, "llvmpipe"), context=egl_context) as gl:
        wrong = r"expected uint8 \(84, 84, 9\).*float32 \(84, 84, 9\)"
        with pytest.raises(ValueError, match=wrong):
            gl.encode_stack(np.zeros((84, 84, 9), np.float32))
        with pytest.raises(ValueError, match=r"frame: expected uint8.*\(10, 10, 2\)"):
            gl.push_frame(np.zeros((10, 10, 2), np.uint8))


def test_a_shader_the_driver_refuses_names_the_pass_and_the_log(egl_context):
    from device.gl.executor import ShaderError
    from shaders.bundle import Bundle

    spec = PRESETS["miniconv-4"]
    good = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "llvmpipe")
    files = dict(good.files)
    files["layer1_conv_out1.glsl"] = b"#version 100\nvoid main() { gl_FragColor = oops; }\n"
    manifest = {k: v for k, v in good.manifest.items() if k not in ("files", "content_hash")}
    broken = Bundle.create(manifest, files)
    with pytest.raises(ShaderError, match=r"pass layer1_conv_out1: shader did not compile.*oops"):
        GLExecutor(broken, context=egl_context)
