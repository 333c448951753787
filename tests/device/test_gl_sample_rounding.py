"""The per-sample rounding with the byte scale as a uniform: exact against numpy and torch on
llvmpipe, and the same bytes as the earlier constant-scale shaders, on both GLES dialects."""

import numpy as np
import pytest

from device.gl.executor import GLExecutor
from shaders.bundle import Bundle
from shaders.compiler import compile_encoder
from shaders.reference import NumpyExecutor
from shaders.spec import PRESETS
from shaders.weights import random_weights
from tests.strategies import random_spec, tolerated_mismatches
from trainer.library.miniconv import MiniConvEncoder
from trainer.library.parity import compare, torch_encode


def assert_exact(label: str, a: np.ndarray, b: np.ndarray) -> None:
    p = compare(a, b)
    assert p.max_difference <= 1 and p.exact_fraction >= 0.999, p.line(label)


def encode_both(context, bundle: Bundle, stacks: np.ndarray, frames: list[np.ndarray]):
    with GLExecutor(bundle, context=context) as gl:
        encoded = np.stack([gl.encode_stack(s) for s in stacks])
        pushed = [gl.push_frame(f) for f in frames]
    return encoded, np.stack(pushed) if pushed else None


@pytest.mark.parametrize("preset, height, width, seed", [
    ("miniconv-4", 84, 84, 0), ("miniconv-4", 400, 400, 1), ("miniconv-4", 250, 333, 2),
    ("miniconv-16", 120, 160, 3), ("miniconv-16", 37, 53, 4),
])
def test_uniform_scale_matches_numpy_torch_and_the_constant_scale(egl_context, preset, height,
                                                                  width, seed):
    spec = PRESETS[preset].with_input(height, width)
    rng = np.random.default_rng(seed)
    weights = random_weights(spec, rng)
    stacks = rng.integers(0, 256, (2, height, width, 9), np.uint8)
    frames = [rng.integers(0, 256, (height + 7 * i, width + 5, 4), np.uint8) for i in range(3)]
    bundle = compile_encoder(spec, weights, "llvmpipe")
    assert bundle.manifest["rounding"] == "uniform-scale"
    fast_stacks, fast_frames = encode_both(egl_context, bundle, stacks, frames)

    ref = NumpyExecutor(spec, weights)
    assert_exact("gl vs numpy (stacks)", fast_stacks, np.stack([ref.encode_stack(s)
                                                                for s in stacks]))
    assert_exact("gl vs numpy (frames)", fast_frames, np.stack([ref.push_frame(f)
                                                                for f in frames]))
    enc = MiniConvEncoder(spec)
    enc.load_weights(weights)
    assert_exact("gl vs torch", fast_stacks, torch_encode(enc, stacks))

    before = compile_encoder(spec, weights, "llvmpipe", rounding="constant-scale")
    slow_stacks, slow_frames = encode_both(egl_context, before, stacks, frames)
    # The same arithmetic as before, only the scale's spelling differs: the same bytes.
    np.testing.assert_array_equal(fast_stacks, slow_stacks)
    np.testing.assert_array_equal(fast_frames, slow_frames)


def test_random_specs_give_the_same_bytes_as_the_constant_scale(egl_context):
    rng = np.random.default_rng(17)
    for _ in range(3):
        spec = random_spec(rng)
        weights = random_weights(spec, rng)
        stacks = rng.integers(0, 256, (2, spec.height, spec.width, 3 * spec.frame_stack),
                              np.uint8)
        outs = []
        for rounding in ("uniform-scale", "constant-scale"):
            bundle = compile_encoder(spec, weights, "llvmpipe", rounding=rounding)
            outs.append(encode_both(egl_context, bundle, stacks, [])[0])
        np.testing.assert_array_equal(outs[0], outs[1], err_msg=spec.to_json())


@pytest.mark.parametrize("height, width, seed", [(84, 84, 5), (96, 130, 6), (400, 400, 7)])
def test_gles3_dialect_with_the_uniform_scale_matches(egl_context_es3, height, width, seed):
    spec = PRESETS["miniconv-16"].with_input(height, width)
    rng = np.random.default_rng(seed)
    weights = random_weights(spec, rng)
    bundle = compile_encoder(spec, weights, "jetson-nano")
    assert "uniform float u_byte_scale;" in bundle.text("layer0_conv_out0.glsl")
    stacks = rng.integers(0, 256, (2, height, width, 9), np.uint8)
    ours, _ = encode_both(egl_context_es3, bundle, stacks, [])
    ref = NumpyExecutor(spec, weights)
    assert_exact("gles3 vs numpy", ours, np.stack([ref.encode_stack(s) for s in stacks]))


def test_a_schema_1_bundle_without_uniforms_still_runs(egl_context, tmp_path):
    spec = PRESETS["miniconv-4"]
    rng = np.random.default_rng(8)
    weights = random_weights(spec, rng)
    old = compile_encoder(spec, weights, "llvmpipe", rounding="constant-scale")
    manifest = {k: v for k, v in old.manifest.items()
                if k not in ("files", "content_hash", "rounding", "uniforms")}
    manifest["schema_version"] = 1
    loaded = Bundle.load(Bundle.create(manifest, old.files).write(tmp_path / "v1"))
    obs = rng.integers(0, 256, (1, 84, 84, 9), np.uint8)
    got, _ = encode_both(egl_context, loaded, obs, [])
    p = compare(got[0], NumpyExecutor(spec, weights).encode_stack(obs[0]))
    assert p.max_difference <= 1, p.line("schema 1 bundle vs numpy")
    assert round((1 - p.exact_fraction) * p.elements) <= tolerated_mismatches(p.elements)


def test_executors_sharing_a_context_survive_each_others_close(egl_context):
    spec = PRESETS["miniconv-4"]
    rng = np.random.default_rng(9)
    weights = random_weights(spec, rng)
    obs = rng.integers(0, 256, (84, 84, 9), np.uint8)
    want = NumpyExecutor(spec, weights).encode_stack(obs)
    bundle = compile_encoder(spec, weights, "llvmpipe")
    with GLExecutor(bundle, context=egl_context) as first:
        # The second one's quad buffer is the last one bound; closing it deletes that buffer.
        GLExecutor(bundle, context=egl_context).close()
        assert_exact("after another executor closed", first.encode_stack(obs), want)
