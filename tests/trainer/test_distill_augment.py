"""Capture augmentation in distillation (trainer.distill.CaptureAugment): seeded, stack-wise,
within the capture conditions' ranges, and off unless asked for."""

import numpy as np
import pytest

from device.capture import conditions as cc
from trainer.distill import DEFAULT_AUGMENT, CaptureAugment, DistillConfig
from trainer.training import TrainConfig


def batch(b: int = 8) -> np.ndarray:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (b, 3, 20, 20), dtype=np.uint8)
    return np.concatenate([frame] * 3, axis=1)  # three equal frames per stack


def test_parse_names_and_default():
    assert CaptureAugment.parse("default").kinds == DEFAULT_AUGMENT
    assert CaptureAugment.parse("shift, gamma").kinds == ("shift", "gamma")
    with pytest.raises(ValueError, match="augment"):
        CaptureAugment.parse("shift,blur")
    with pytest.raises(ValueError, match="augment"):
        DistillConfig(augment="nope").validate(TrainConfig())
    assert DistillConfig().augment is None


def test_same_seed_same_batch_and_input_untouched():
    obs = batch()
    keep = obs.copy()
    aug = CaptureAugment.parse("default")
    a = aug(obs, np.random.default_rng(3))
    b = aug(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(obs, keep)
    assert a.shape == obs.shape and a.dtype == np.uint8
    assert not np.array_equal(a, aug(obs, np.random.default_rng(4)))


def test_photometric_draws_are_the_same_for_every_frame_of_a_stack():
    obs = batch()
    out = CaptureAugment(("range", "gamma", "gain"), p=1.0)(obs, np.random.default_rng(1))
    np.testing.assert_array_equal(out[:, 0:3], out[:, 3:6])
    np.testing.assert_array_equal(out[:, 3:6], out[:, 6:9])
    assert not np.array_equal(out, obs)


def test_range_alone_is_one_of_the_two_quantisation_tables():
    obs = batch(16)
    out = CaptureAugment(("range",), p=1.0)(obs, np.random.default_rng(2))
    tables = [cc.QuantRange(d).luts()[0] for d in cc.QuantRange.DIRECTIONS]
    for i in range(len(obs)):
        assert any(np.array_equal(out[i], t[obs[i]]) for t in tables)


def test_shift_moves_the_whole_stack_by_at_most_pad():
    obs = batch()
    out = CaptureAugment(("shift",), pad=2)(obs, np.random.default_rng(5))
    for i in range(len(obs)):
        padded = np.pad(obs[i], ((0, 0), (2, 2), (2, 2)), mode="edge")
        assert any(np.array_equal(out[i], padded[:, dy:dy + 20, dx:dx + 20])
                   for dy in range(5) for dx in range(5))


def test_repeat_copies_a_frame_onto_the_next():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (6, 9, 4, 4), dtype=np.uint8)
    out = CaptureAugment(("repeat",), p=1.0)(obs, np.random.default_rng(1))
    for i in range(len(obs)):
        same = [np.array_equal(out[i, 3 * k:3 * k + 3], out[i, 3 * k - 3:3 * k])
                for k in (1, 2)]
        assert any(same)
