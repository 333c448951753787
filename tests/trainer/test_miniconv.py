"""The torch encoder trains as the device runs: parity with the numpy reference, STE, shapes."""

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shaders.reference import NumpyExecutor
from shaders.spec import PRESETS
from shaders.weights import random_weights
from tests.strategies import encoder_specs, random_spec, tolerated_mismatches
from trainer.library.miniconv import MiniConvEncoder, MiniConvHead, store_rgba8
from trainer.library.parity import compare, torch_encode, torch_vs_executor


# Fixed draws, as in tests/device/test_gl_parity.py: one flipped rounding boundary in an early
# layer can fan out past the per-example count bound; the aggregate test below is the criterion.
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow],
          derandomize=True, database=None)
@given(spec=encoder_specs(), seed=st.integers(0, 2**31 - 1))
def test_torch_eval_matches_numpy_reference_on_random_specs(spec, seed):
    rng = np.random.default_rng(seed)
    encoder = MiniConvEncoder(spec)
    encoder.load_weights(random_weights(spec, rng))
    stacks = rng.integers(0, 256, (3, spec.height, spec.width, 3 * spec.frame_stack), np.uint8)
    p = torch_vs_executor(encoder, NumpyExecutor(spec, encoder.export_weights()), stacks)
    assert p.max_difference <= 1, p.line("torch vs numpy")
    assert round((1 - p.exact_fraction) * p.elements) <= tolerated_mismatches(p.elements)


def test_torch_and_numpy_agree_on_999_in_1000_bytes_over_random_specs():
    rng = np.random.default_rng(7)
    ours, theirs = [], []
    for _ in range(40):
        spec = random_spec(rng)
        encoder = MiniConvEncoder(spec)
        encoder.load_weights(random_weights(spec, rng))
        stacks = rng.integers(0, 256, (2, spec.height, spec.width, 3 * spec.frame_stack),
                              np.uint8)
        ref = NumpyExecutor(spec, encoder.export_weights())
        ours.append(torch_encode(encoder, stacks).ravel())
        theirs.append(np.stack([ref.encode_stack(s) for s in stacks]).ravel())
    p = compare(np.concatenate(ours), np.concatenate(theirs))
    assert p.ok(), p.line("torch vs numpy over 40 random specs")


def test_storage_rounds_like_rgba8_with_a_straight_through_gradient():
    z = torch.tensor([-0.3, 0.0, 0.5 / 255, 0.3, 1.0, 1.7], requires_grad=True)
    q = store_rgba8(z)
    assert torch.equal(q * 255, torch.tensor([0.0, 0.0, 1.0, 77.0, 255.0, 255.0]))
    q.sum().backward()
    assert z.grad.tolist() == [0.0, 1.0, 1.0, 1.0, 1.0, 0.0]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_preset_output_is_the_uint8_map_the_device_sends(preset):
    spec = PRESETS[preset]
    enc = MiniConvEncoder(spec).eval()
    x = torch.rand(2, 9, 84, 84)
    out = enc.encode_uint8(x)
    assert out.dtype == torch.uint8 and tuple(out.shape) == (2, *spec.output_shape)
    # The stored values are exact multiples of 1/255.
    stored = enc(x)
    assert torch.equal(torch.round(stored * 255) / 255, stored)
    head = MiniConvHead(spec.output_shape, 64)
    assert torch.allclose(head(out), head(stored), atol=1e-6)


def test_wrong_observation_shape_names_expected_and_given():
    enc = MiniConvEncoder(PRESETS["miniconv-4"])
    with pytest.raises(ValueError, match=r"expected \(batch, 9, 84, 84\), got \(1, 12, 84, 84\)"):
        enc(torch.zeros(1, 12, 84, 84))


def test_mismatched_weights_are_refused_before_anything_runs():
    enc = MiniConvEncoder(PRESETS["miniconv-4"])
    weights = enc.export_weights()
    weights["layers.2.weight"] = np.zeros((8, 8, 3, 3), np.float32)
    with pytest.raises(ValueError, match=r"layers.2.weight.*\(8, 8, 3, 3\).*needs \(4, 8, 3, 3\)"):
        enc.load_weights(weights)


@settings(max_examples=30, deadline=None)
@given(h=st.integers(4, 200), w=st.integers(4, 200), out=st.integers(2, 90), data=st.data())
def test_torch_preprocess_reads_the_same_pixels_as_the_reference(h, w, out, data):
    from shaders.preprocess import CropWindow, preprocess_frame
    from trainer.library.miniconv import preprocess_frames

    cw, ch = data.draw(st.integers(1, w)), data.draw(st.integers(1, h))
    crop = CropWindow(data.draw(st.integers(0, w - cw)), data.draw(st.integers(0, h - ch)), cw, ch)
    frame = np.random.default_rng(h + w).integers(0, 256, (h, w, 4), np.uint8)
    ours = preprocess_frames(torch.from_numpy(frame)[None], out, out, crop)[0].numpy()
    np.testing.assert_array_equal(ours, preprocess_frame(frame, out, out, crop)[..., :3])
