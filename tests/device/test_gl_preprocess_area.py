"""The area filter's preprocess pass on a real driver (Mesa llvmpipe in CI) against numpy."""

import numpy as np
import pytest

from device.executors import open_bundle_executor
from device.gl.executor import GLExecutor
from shaders.compiler import compile_encoder
from shaders.preprocess import CropWindow, Preprocess, preprocess_frame
from shaders.reference import NumpyExecutor
from shaders.spec import PRESETS
from shaders.weights import random_weights
from trainer.library.parity import compare

SPEC = PRESETS["miniconv-4"]




def gl_preprocessed(egl_context, frame, out, preprocess, crop=None, profile="llvmpipe"):
    spec = SPEC.with_input(*out)
    weights = random_weights(spec, np.random.default_rng(0))
    bundle = compile_encoder(spec, weights, profile, preprocess=preprocess)
    with GLExecutor(bundle, context=egl_context) as gl:
        gl.upload_frame(frame)
        gl.preprocess(crop)
        return gl.read_stack_frame(spec.frame_stack - 1)


# Shrinking by 7.1x5 (CartPole's render), by non-integer and integer ratios, not at all,
# enlarging, and a non-square output.
@pytest.mark.parametrize("size,out", [((400, 600), (84, 84)), ((97, 301), (84, 84)),
                                      ((168, 168), (84, 84)), ((84, 84), (84, 84)),
                                      ((50, 37), (84, 84)), ((123, 211), (40, 64))])
@pytest.mark.parametrize("channels", [3, 4])
def test_area_pass_matches_numpy_byte_for_byte(egl_context, size, out, channels):
    rng = np.random.default_rng(size[0] * size[1] + channels)
    frame = rng.integers(0, 256, (*size, channels), np.uint8)
    pre = Preprocess("area", CropWindow(0, 0, size[1], size[0]), size)
    got = gl_preprocessed(egl_context, frame, out, pre)
    np.testing.assert_array_equal(got, preprocess_frame(frame, *out, filter="area"))


def test_area_pass_with_a_task_crop_inside_a_device_crop(egl_context):
    rng = np.random.default_rng(7)
    frame = rng.integers(0, 256, (480, 640, 4), np.uint8)
    # The task renders 400x600 and keeps rows 150..329; the device finds its window at (20, 30).
    pre = Preprocess("area", CropWindow(0, 150, 600, 180), (400, 600))
    device_crop = CropWindow(20, 30, 600, 400)
    got = gl_preprocessed(egl_context, frame, (84, 84), pre, device_crop)
    want = preprocess_frame(frame, 84, 84, CropWindow(20, 180, 600, 180), "area")
    np.testing.assert_array_equal(got, want)


def test_unknown_source_size_compiles_the_gles2_budget_and_stays_exact(egl_context):
    rng = np.random.default_rng(8)
    frame = rng.integers(0, 256, (500, 660, 3), np.uint8)  # 7.9x6 boxes: within 8x8
    got = gl_preprocessed(egl_context, frame, (84, 84), Preprocess("area"), profile="pi-zero-2w")
    np.testing.assert_array_equal(got, preprocess_frame(frame, 84, 84, filter="area"))


def test_a_window_beyond_the_compiled_taps_is_refused(egl_context):
    frame = np.zeros((400, 700, 3), np.uint8)  # 700 / 84 needs 9 columns per box
    with pytest.raises(ValueError, match=r"needs 5x9 taps per texel; this bundle's pass has 8x8"):
        gl_preprocessed(egl_context, frame, (84, 84), Preprocess("area"))


def test_encoder_on_area_frames_keeps_the_parity_rule(egl_context):
    """GL push_frame (area pass then the MiniConv passes) against the numpy executor."""
    rng = np.random.default_rng(9)
    weights = random_weights(SPEC, rng)
    pre = Preprocess("area", CropWindow(0, 100, 600, 250), (400, 600))
    bundle = compile_encoder(SPEC, weights, "llvmpipe", preprocess=pre)
    ref = NumpyExecutor(SPEC, weights, pre)
    frames = [rng.integers(0, 256, (400, 600, 3), np.uint8) for _ in range(4)]
    with GLExecutor(bundle, context=egl_context) as gl:
        ours = np.stack([gl.push_frame(f) for f in frames])
    theirs = np.stack([ref.push_frame(f) for f in frames])
    p = compare(ours, theirs)
    assert p.max_difference <= 1 and p.exact_fraction >= 0.999, p.line("gl vs numpy")


def test_numpy_bundle_executor_reads_the_manifest_preprocess(tmp_path):
    rng = np.random.default_rng(10)
    weights = random_weights(SPEC, rng)
    pre = Preprocess("area", CropWindow(0, 100, 600, 250), (400, 600))
    compile_encoder(SPEC, weights, "llvmpipe", preprocess=pre).write(tmp_path / "b")
    frame = rng.integers(0, 256, (400, 600, 3), np.uint8)
    loaded = open_bundle_executor(tmp_path / "b", "numpy")
    assert loaded.preprocess == pre
    np.testing.assert_array_equal(loaded.push_frame(frame),
                                  NumpyExecutor(SPEC, weights, pre).push_frame(frame))
    assert not np.array_equal(loaded.push_frame(frame),
                              NumpyExecutor(SPEC, weights).push_frame(frame))


def test_a_schema_2_bundle_without_preprocess_keeps_nearest(egl_context, tmp_path):
    from shaders.bundle import Bundle

    rng = np.random.default_rng(11)
    new = compile_encoder(SPEC, random_weights(SPEC, rng), "llvmpipe")
    manifest = {k: v for k, v in new.manifest.items()
                if k not in ("files", "content_hash", "preprocess")}
    manifest["schema_version"] = 2
    old = Bundle.load(Bundle.create(manifest, new.files).write(tmp_path / "v2"))
    frame = rng.integers(0, 256, (400, 600, 3), np.uint8)
    with GLExecutor(old, context=egl_context) as gl:
        gl.upload_frame(frame)
        gl.preprocess(None)
        got = gl.read_stack_frame(SPEC.frame_stack - 1)
    np.testing.assert_array_equal(got, preprocess_frame(frame, 84, 84))
