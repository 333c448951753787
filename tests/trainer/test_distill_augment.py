"""Capture augmentation in distillation (trainer.lab.distillation.state_distill.CaptureAugment):
seeded, stack-wise, within the capture conditions' ranges, colour before the resize, and off unless
asked for."""

import numpy as np
import pytest

from device.capture import conditions as cc
from trainer.lab.distillation.state_distill import DEFAULT_AUGMENT, CaptureAugment, DistillConfig
from trainer.library.training import TrainConfig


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


def test_colour_kinds_leave_the_minibatch_alone_and_draw_seeded_tables():
    obs = batch()
    aug = CaptureAugment(("range", "gamma", "gain"), p=1.0)
    np.testing.assert_array_equal(aug(obs, np.random.default_rng(1)), obs)
    a, b = aug.colour(7, 0), aug.colour(7, 0)
    first = a()
    assert first.shape == (3, 256) and first.dtype == np.uint8
    np.testing.assert_array_equal(first, b())  # same seed and index, same draws
    assert not np.array_equal(first, aug.colour(7, 1)())  # each environment its own
    assert CaptureAugment(("shift",)).colour(7, 0) is None


def test_range_alone_draws_one_of_the_two_quantisation_tables():
    draw = CaptureAugment(("range",), p=1.0).colour(2, 0)
    tables = [cc.QuantRange(d).luts() for d in cc.QuantRange.DIRECTIONS]
    for _ in range(8):
        luts = draw()
        assert any(np.array_equal(luts, t) for t in tables)


def test_colour_is_drawn_per_episode_and_applied_before_the_resize():
    """The rollout's frames are render() -> the drawn tables -> the area filter on the crop:
    the chain's order, which differs from the tables applied after the filter."""
    from trainer.library import pixel_envs as envs

    draws = []

    def colour():
        draws.append(cc.Gamma(0.3).luts() if len(draws) % 2 == 0 else None)
        return draws[-1]

    pre = envs.task_preprocess("cartpole", "area", crop=True)
    env = envs.make_pixel_env("cartpole", preprocess=pre, colour=colour)
    obs, _ = env.reset(seed=3)
    assert len(draws) == 1
    raw = env.unwrapped.render()
    expected = envs.preprocess_frame(cc.apply_luts(raw, draws[0]), envs.FRAME_SIZE,
                                     envs.FRAME_SIZE, pre.window(*raw.shape[:2]), "area")[..., :3]
    np.testing.assert_array_equal(obs[..., -3:], expected)
    after = cc.apply_luts(envs.preprocess_frame(raw, envs.FRAME_SIZE, envs.FRAME_SIZE,
                                                pre.window(*raw.shape[:2]), "area")[..., :3],
                          draws[0])
    assert not np.array_equal(expected, after)  # the order matters on the pole's edges
    pixels = env.env  # the PixelObservation under the frame stack
    for _ in range(envs.COLOUR_EVERY - 1):
        pixels.observation(None)  # the next frames of the episode
    assert len(draws) == 1  # one draw holds for COLOUR_EVERY frames
    pixels.observation(None)
    assert len(draws) == 2
    env.reset(seed=4)
    assert len(draws) == 3  # and a new episode draws afresh
    env.close()
    with pytest.raises(ValueError, match="colour: hopper draws its 84x84 view directly"):
        envs.make_pixel_env("hopper", colour=colour)


def test_minigrids_view_takes_the_colour_as_its_host_screen_would_show_it():
    """The host draws the view with each pixel repeated and the device's nearest resample
    takes one back: the chain's colour on the screen is the same colour on the view."""
    from trainer.library import pixel_envs as envs

    luts = cc.Gain((1.1, 1.0, 0.9)).luts()
    plain = envs.make_pixel_env("minigrid-doorkey", frame_stack=1)
    coloured = envs.make_pixel_env("minigrid-doorkey", frame_stack=1, colour=lambda: luts)
    a, b = plain.reset(seed=5)[0], coloured.reset(seed=5)[0]
    np.testing.assert_array_equal(b, cc.apply_luts(a, luts))
    assert not np.array_equal(a, b)
    for action in (1, 2, 2):
        a, b = plain.step(action)[0], coloured.step(action)[0]
        np.testing.assert_array_equal(b, cc.apply_luts(a, luts))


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


def test_a_lost_frame_moves_the_host_one_more_step_with_the_input_held():
    from trainer.library.pixel_envs import FrameDrops, make_pixel_env

    augment = CaptureAugment.parse("drop")
    rate, rng = augment.drops(seed=0, index=1)
    assert rate == 0.1 and CaptureAugment.parse("gamma").drops(0, 1) is None
    lossy = make_pixel_env("cartpole", drops=(0.5, rng))
    plain = make_pixel_env("cartpole")
    drops = next(w for w in _wrappers(lossy) if isinstance(w, FrameDrops))
    obs, _ = lossy.reset(seed=7)
    plain_obs, _ = plain.reset(seed=7)
    np.testing.assert_array_equal(obs, plain_obs)
    for step in range(12):
        action = step % 2
        before = drops.dropped
        obs, reward, terminated, _, _ = lossy.step(action)
        plain_obs, plain_reward, plain_terminated, _, _ = plain.step(action)
        if drops.dropped > before and not plain_terminated:  # lost: the host stepped again
            plain_obs, again, plain_terminated, _, _ = plain.step(action)
            plain_reward += again
        # the stack took only the step's last frame (after a loss: the second one's)
        np.testing.assert_array_equal(obs[..., -3:], plain_obs[..., -3:])
        np.testing.assert_array_equal(lossy.unwrapped.state, plain.unwrapped.state)
        assert reward == plain_reward and terminated == plain_terminated
        if terminated:
            break
    assert drops.dropped > 0  # seeded: some frames were lost in these 12 steps
    with pytest.raises(ValueError, match="turn-based"):
        make_pixel_env("minigrid-empty", drops=(0.1, np.random.default_rng(0)))


def _wrappers(env):
    while hasattr(env, "env"):
        yield env
        env = env.env
