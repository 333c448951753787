"""A pointing student's capture colour augmentation: each epoch's observations are the
captures mapped through a seeded colour draw, then the environment's own preprocess."""

import numpy as np
import pytest

from device.capture.conditions import apply_luts, random_colour_luts
from shaders.preprocess import preprocess_frame
from trainer.lab.web_students.pointing_distill import (
    COLOUR_AUGMENT,
    ColourAugmentedFrames,
    WebDistillConfig,
    colour_kinds,
)


def captures(n=6, seed=1):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        frame = np.full((210, 160, 3), 255, np.uint8)  # a white page with a grey button
        x, y = rng.integers(10, 120), rng.integers(60, 180)
        frame[y:y + 20, x:x + 30] = (200, 200, 200)
        frame[:50] = (255, 255, 0)  # the instruction bar
        frames.append(frame)
    return frames


def test_each_observation_is_its_capture_coloured_then_preprocessed():
    frames = captures()
    made = ColourAugmentedFrames(frames, (84, 84), "area", COLOUR_AUGMENT, seed=3)
    # the same seeded draws, one per capture in order
    rng = np.random.default_rng([3, 0xC010])
    epoch = made.epoch()
    assert epoch.shape == (6, 84, 84, 3) and epoch.dtype == np.uint8
    coloured = 0
    for frame, obs in zip(frames, epoch, strict=True):
        luts = random_colour_luts(rng, COLOUR_AUGMENT)
        expected = frame if luts is None else apply_luts(frame, luts)
        assert np.array_equal(obs, preprocess_frame(expected, 84, 84, None, "area")[..., :3])
        coloured += luts is not None
    assert 0 < coloured  # seed 3 draws colour for some captures...
    nominal = np.stack([preprocess_frame(f, 84, 84, None, "area")[..., :3] for f in frames])
    assert not np.array_equal(epoch, nominal)  # ...so the epoch is not the plain data
    assert not np.array_equal(made.epoch(), epoch)  # and every epoch draws afresh


def test_the_same_seed_makes_the_same_epochs():
    a = ColourAugmentedFrames(captures(), (84, 84), "area", ("gamma",), seed=5)
    b = ColourAugmentedFrames(captures(), (84, 84), "area", ("gamma",), seed=5)
    assert all(np.array_equal(a.epoch(), b.epoch()) for _ in range(3))


def test_only_colour_kinds_are_taken():
    assert colour_kinds("default") == COLOUR_AUGMENT
    assert colour_kinds(" gamma, range ") == ("gamma", "range")
    for bad in ("shift", "gamma,noise", ""):
        with pytest.raises(ValueError, match="a comma-separated list of gamma, gain, range"):
            colour_kinds(bad)
    with pytest.raises(ValueError, match=r"augment = 'repeat'"):
        WebDistillConfig(augment="repeat")
