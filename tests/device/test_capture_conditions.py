"""Capture conditions (device.capture.conditions): each transform exact and seeded, known values
on simple inputs, compositions, and the lookup tables augmentation reuses."""

import numpy as np
import pytest

from device.capture import colour
from device.capture import conditions as cc

H, W = 24, 32


def gradient(channels: int = 3) -> np.ndarray:
    """A frame that uses many code values in every channel (alpha, if any, a pattern too)."""
    y, x = np.mgrid[0:H, 0:W]
    planes = [(x * 8 + y) % 256, (y * 11 + x * 3) % 256, (255 - x * 7) % 256, (x + y) % 256]
    return np.stack(planes[:channels], axis=-1).astype(np.uint8)


def flat(value: tuple[int, ...], h: int = H, w: int = W) -> np.ndarray:
    return np.broadcast_to(np.array(value, np.uint8), (h, w, len(value))).copy()


ALL = [
    cc.Identity(), cc.QuantRange("full_to_limited"), cc.QuantRange("limited_to_full"),
    cc.Gamma(0.3), cc.Gamma(-0.3), cc.Gain((1.1, 1.1, 1.1)), cc.Gain((1.1, 1.0, 0.9)),
    cc.Chroma422(), cc.Chroma420(), cc.WindowScale(1.1, (3, 2)), cc.WindowScale(0.9),
    cc.WindowOffset(5, -3), cc.Pointer(), cc.Pointer(at=(4, 4)), cc.FrameRepeat(0.5),
    cc.FrameDrop(0.3), cc.Jpeg(75), cc.SensorNoise(3.0),
    cc.Compose((cc.QuantRange(), cc.Gamma(0.3), cc.SensorNoise(2.0))),
]


def run_sequence(condition: cc.Condition, seed: int, frames: int = 6) -> list[bytes | None]:
    condition.reset()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(frames):
        frame = np.roll(gradient(4), i, axis=1)
        result = condition(frame, rng)
        out.append(None if result is None else result.tobytes())
    return out


@pytest.mark.parametrize("condition", ALL, ids=lambda c: c.name)
def test_same_seed_same_bytes_and_shape_dtype_alpha_kept(condition):
    first, second = run_sequence(condition, 7), run_sequence(condition, 7)
    assert first == second
    frame = gradient(4)
    condition.reset()
    out = condition(frame, np.random.default_rng(0))
    if out is not None:
        assert out.dtype == np.uint8 and out.shape == frame.shape
        assert not np.shares_memory(out, frame)
        if not isinstance(condition, (cc.WindowScale, cc.WindowOffset, cc.Compose)):
            np.testing.assert_array_equal(out[..., 3], frame[..., 3])  # alpha passes through
    out3 = condition(gradient(3), np.random.default_rng(0))
    assert out3 is None or out3.shape == (H, W, 3)


@pytest.mark.parametrize("condition", [cc.Pointer(), cc.FrameRepeat(0.5), cc.FrameDrop(0.5),
                                       cc.SensorNoise(3.0)], ids=lambda c: c.name)
def test_the_random_ones_differ_between_seeds(condition):
    assert run_sequence(condition, 1, 12) != run_sequence(condition, 2, 12)


@pytest.mark.parametrize("condition", [cc.QuantRange(), cc.Gamma(0.3), cc.Gain((1.1, 1, 0.9)),
                                       cc.Chroma422(), cc.Chroma420(), cc.WindowScale(1.1),
                                       cc.WindowOffset(2, 2), cc.Pointer(at=(3, 3)),
                                       cc.Jpeg(75)], ids=lambda c: c.name)
def test_the_deterministic_ones_ignore_the_seed(condition):
    assert run_sequence(condition, 1) == run_sequence(condition, 2)


def test_full_to_limited_maps_black_to_16_white_to_235():
    lut = cc.QuantRange("full_to_limited").luts()[0]
    assert lut[0] == 16 and lut[255] == 235 and lut[128] == 126  # 16 + floor((219*128+127)/255)
    assert np.all(np.diff(lut.astype(int)) >= 0) and np.all(np.diff(lut.astype(int)) <= 1)
    out = cc.QuantRange()(flat((0, 255, 128)), None)
    assert tuple(out[0, 0]) == (16, 235, 126)


def test_limited_to_full_maps_16_to_black_235_to_white_and_clips_outside():
    lut = cc.QuantRange("limited_to_full").luts()[0]
    assert lut[16] == 0 and lut[235] == 255
    assert np.all(lut[:17] == 0) and np.all(lut[235:] == 255)


def test_limited_then_full_is_the_identity_within_one_code():
    x = np.arange(256)
    there = cc.QuantRange("full_to_limited").luts()[0]
    back = cc.QuantRange("limited_to_full").luts()[0][there]
    assert np.abs(back.astype(int) - x).max() <= 1
    assert back[0] == 0 and back[255] == 255


def test_gamma_zero_is_the_identity_and_the_ends_stay():
    frame = gradient(4)
    np.testing.assert_array_equal(cc.Gamma(0.0)(frame, None), frame)
    for delta in (0.3, -0.3):
        lut = cc.Gamma(delta).luts()[0]
        assert lut[0] == 0 and lut[255] == 255
    # mid-grey: 255 * (128/255) ** 1.3 = 104.09..., ** 0.7 = 157.40...
    assert cc.Gamma(0.3).luts()[0][128] == 104
    assert cc.Gamma(-0.3).luts()[0][128] == 157


def test_gain_scales_rounds_and_clips_per_channel():
    out = cc.Gain((1.1, 1.0, 0.9))(flat((100, 100, 100)), None)
    assert tuple(out[0, 0]) == (110, 100, 90)
    out = cc.Gain((1.1, 1.1, 1.1))(flat((240, 5, 15)), None)
    assert tuple(out[0, 0]) == (255, 6, 17)  # 264 clips; 5.5 and 16.5 round half up
    assert cc.Gain((1.1, 1.1, 1.1)).name == "gain x1.1"
    np.testing.assert_array_equal(cc.Gain()(gradient(), None), gradient())


def test_luts_compose_exactly():
    a, b = cc.QuantRange(), cc.Gamma(0.3)
    frame = gradient()
    both = cc.apply_luts(frame, cc.compose_luts(a.luts(), b.luts()))
    np.testing.assert_array_equal(both, b(a(frame, None), None))
    np.testing.assert_array_equal(cc.apply_luts(frame, cc.IDENTITY_LUTS), frame)


def pairs_equal(frame: np.ndarray) -> np.ndarray:
    """`frame` with every pixel pair (columns 2k, 2k+1) equal."""
    return np.repeat(frame[:, 0::2], 2, axis=1)


@pytest.mark.parametrize("encoding", [colour.TC358743_UYVY, colour.Encoding("bt601", True)])
def test_422_of_equal_pixel_pairs_is_the_colour_modules_round_trip(encoding):
    frame = pairs_equal(gradient())
    out = cc.Chroma422(encoding)(frame, None)
    expect = colour.decode_uyvy(colour.rgb_to_uyvy(frame, encoding), encoding)
    np.testing.assert_array_equal(out, expect)
    # with no chroma to share, what is left is the colour module's rounding: a few codes
    assert np.abs(out.astype(int) - frame.astype(int)).max() <= 3


def test_422_shares_chroma_between_pixel_pairs():
    frame = np.zeros((2, 4, 3), np.uint8)
    frame[:, 0] = (255, 0, 0)  # red beside black: the pair's chroma is their average
    out = cc.Chroma422(colour.Encoding("bt601", True))(frame, None)
    assert out[0, 0, 0] < 255 and out[0, 1, 0] > 0
    np.testing.assert_array_equal(out[:, 2:], 0)  # the black pair stays black


def test_420_of_equal_row_pairs_equals_422_and_averages_otherwise():
    enc = colour.Encoding("bt601", True)
    frame = np.repeat(pairs_equal(gradient())[0::2], 2, axis=0)  # 2x2 blocks equal
    np.testing.assert_array_equal(cc.Chroma420(enc)(frame, None), cc.Chroma422(enc)(frame, None))
    two = np.zeros((2, 2, 3), np.uint8)
    two[0] = (255, 0, 0)
    bus = colour.rgb_to_uyvy(two, enc)
    out = cc.Chroma420(enc)(two, None)
    u = (int(bus[0, 0]) + int(bus[1, 0]) + 1) >> 1
    v = (int(bus[0, 2]) + int(bus[1, 2]) + 1) >> 1
    merged = bus.copy()
    merged[:, 0], merged[:, 2] = u, v
    np.testing.assert_array_equal(out, colour.decode_uyvy(merged, enc))


def test_420_keeps_an_odd_last_row():
    enc = colour.Encoding("bt601", True)
    frame = gradient()[:5]
    out = cc.Chroma420(enc)(frame, None)
    np.testing.assert_array_equal(out[4], cc.Chroma422(enc)(frame, None)[4])


def test_window_scale_one_is_the_identity_and_two_doubles_about_the_origin():
    frame = gradient(4)
    np.testing.assert_array_equal(cc.WindowScale(1.0, (5, 7))(frame, None), frame)
    small = np.arange(16, dtype=np.uint8).reshape(4, 4, 1).repeat(3, axis=2)
    out = cc.WindowScale(2.0)(small, None)
    np.testing.assert_array_equal(out[..., 0], [[0, 0, 1, 1], [0, 0, 1, 1],
                                                [4, 4, 5, 5], [4, 4, 5, 5]])
    # about (2, 2): the origin pixel stays where it was
    out = cc.WindowScale(2.0, (2, 2))(small, None)
    assert out[2, 2, 0] == small[2, 2, 0] and out[3, 3, 0] == small[2, 2, 0]
    assert out[0, 0, 0] == small[1, 1, 0]


def test_window_scale_down_shows_the_black_desktop_beyond_the_frame():
    frame = flat((200, 200, 200, 9), 10, 10)
    out = cc.WindowScale(0.5)(frame, None)
    np.testing.assert_array_equal(out[:5, :5], frame[:5, :5])
    np.testing.assert_array_equal(out[5:, :, :3], 0)
    assert np.all(out[5:, :, 3] == 255)


def test_window_offset_moves_and_fills_with_desktop():
    frame = gradient(4)
    out = cc.WindowOffset(3, -2)(frame, None)
    np.testing.assert_array_equal(out[:-2, 3:], frame[2:, :-3])
    np.testing.assert_array_equal(out[:, :3, :3], 0)
    np.testing.assert_array_equal(out[-2:, :, :3], 0)
    np.testing.assert_array_equal(cc.WindowOffset(0, 0)(frame, None), frame)
    assert np.all(cc.WindowOffset(W, 0)(frame, None)[..., :3] == 0)


def test_pointer_draws_the_arrow_at_its_tip():
    frame = flat((100, 100, 100), 30, 30)
    out = cc.Pointer(at=(5, 6))(frame, None)
    mask, colour_ = cc._sprite(cc.ARROW)
    sh, sw = mask.shape
    patch = out[6:6 + sh, 5:5 + sw, 0]
    np.testing.assert_array_equal(patch[mask], colour_[mask])
    np.testing.assert_array_equal(patch[~mask], 100)
    changed = np.any(out != frame, axis=2)
    assert changed.sum() == mask.sum() - (colour_[mask] == 100).sum()
    assert not changed[:6].any() and not changed[:, :5].any()
    # clipped at the edge, and off the frame entirely
    edge = cc.Pointer(at=(25, 25))(frame, None)
    np.testing.assert_array_equal(edge[25:, 25:, 0][mask[:5, :5]], colour_[:5, :5][mask[:5, :5]])
    np.testing.assert_array_equal(cc.Pointer(at=(40, 40))(frame, None), frame)


def test_pointer_position_is_seeded_within_its_region():
    frame = flat((100, 100, 100), 60, 80)
    pointer = cc.Pointer(region=(10, 20, 30, 5))
    rng = np.random.default_rng(3)
    spots = [pointer.position(frame, rng) for _ in range(50)]
    assert all(10 <= x < 40 and 20 <= y < 25 for x, y in spots)
    assert spots == [pointer.position(frame, r) for r in [np.random.default_rng(3)]
                     for _ in range(50)]


def test_frame_repeat_returns_the_previous_frame_and_never_the_first():
    rep = cc.FrameRepeat(0.5)
    rng = np.random.default_rng(0)
    draws = np.random.default_rng(0).random(40) < 0.5
    frames = [flat((i, i, i), 2, 2) for i in range(40)]
    shown = [int(rep(f, rng)[0, 0, 0]) for f in frames]
    expect, last = [], None
    for i, repeat in enumerate(draws):
        if repeat and last is not None:
            expect.append(last)
        else:
            last = i
            expect.append(i)
    assert shown == expect and shown[0] == 0 and len(set(shown)) < 40
    rep.reset()
    assert rep(flat((99, 99, 99), 2, 2), np.random.default_rng(1))[0, 0, 0] == 99


def test_frame_drop_drops_at_its_rate():
    drop = cc.FrameDrop(0.2)
    rng = np.random.default_rng(5)
    frame = flat((1, 2, 3), 2, 2)
    dropped = sum(drop(frame, rng) is None for _ in range(2000))
    assert 340 < dropped < 460
    assert cc.FrameDrop(0.0)(frame, rng) is not None


def test_jpeg_is_pillows_round_trip_and_near_the_input():
    import io

    from PIL import Image

    frame = gradient()
    out = cc.Jpeg(75)(frame, None)
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, "JPEG", quality=75)
    np.testing.assert_array_equal(out, np.asarray(Image.open(io.BytesIO(buf.getvalue()))))
    smooth = flat((120, 130, 140))
    assert np.abs(cc.Jpeg(75)(smooth, None).astype(int) - smooth).max() <= 2


def test_sensor_noise_is_seeded_gaussian_rounded_and_clipped():
    frame = flat((128, 0, 255), 64, 64)
    out = cc.SensorNoise(3.0)(frame, np.random.default_rng(11))
    noise = np.random.default_rng(11).normal(0, 3.0, (64, 64, 3))
    expect = np.clip(np.floor(frame + noise + 0.5), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(out, expect)
    assert abs(out[..., 0].astype(float).std() - 3.0) < 0.3
    assert out[..., 1].min() == 0 and out[..., 2].max() == 255
    np.testing.assert_array_equal(cc.SensorNoise(0.0)(frame, np.random.default_rng(0)), frame)


def test_compose_applies_in_order_and_propagates_drops_and_reset():
    frame = gradient()
    combo = cc.Compose((cc.QuantRange(), cc.Gamma(0.3)))
    np.testing.assert_array_equal(combo(frame, None),
                                  cc.Gamma(0.3)(cc.QuantRange()(frame, None), None))
    assert combo.name == "range full->limited + gamma +0.3"
    assert cc.Compose((cc.Gamma(0.3),), label="x").name == "x"
    assert cc.Compose((cc.FrameDrop(0.5), cc.Gamma(0.1)))(frame, _always(0.0)) is None
    rep = cc.FrameRepeat(0.9)
    combo = cc.Compose((rep,))
    combo(frame, np.random.default_rng(0))
    assert rep._last is not None
    combo.reset()
    assert rep._last is None
    np.testing.assert_array_equal(cc.Compose(())(frame, None), frame)


def _always(value: float):
    class Fixed:
        def random(self):
            return value

    return Fixed()


def test_random_instances_stay_in_the_issues_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        assert -0.3 <= cc.Gamma.random(rng).delta <= 0.3
        assert all(0.9 <= g <= 1.1 for g in cc.Gain.random(rng).gains)
        assert cc.QuantRange.random(rng).direction in cc.QuantRange.DIRECTIONS


@pytest.mark.parametrize("bad", [lambda: cc.QuantRange("sideways"), lambda: cc.Gamma(-1.0),
                                 lambda: cc.Gain((1.0, 1.0)), lambda: cc.WindowScale(0.0),
                                 lambda: cc.FrameRepeat(1.0), lambda: cc.FrameDrop(-0.1),
                                 lambda: cc.Jpeg(0), lambda: cc.SensorNoise(-1.0)])
def test_bad_settings_are_one_line_errors(bad):
    with pytest.raises(ValueError):
        bad()


def test_frames_are_checked():
    with pytest.raises(ValueError, match="uint8"):
        cc.Gamma(0.1)(np.zeros((4, 4, 3), np.float32), None)
    with pytest.raises(ValueError, match="H, W, 3"):
        cc.Gamma(0.1)(np.zeros((4, 4), np.uint8), None)


def test_within_applies_to_the_box_only_in_box_coordinates():
    frame = gradient(4)
    box = (8, 4, 16, 12)
    out = cc.Within(box, cc.Gamma(0.3))(frame, None)
    np.testing.assert_array_equal(out[4:16, 8:24], cc.Gamma(0.3)(frame[4:16, 8:24], None))
    outside = np.ones(frame.shape[:2], bool)
    outside[4:16, 8:24] = False
    np.testing.assert_array_equal(out[outside], frame[outside])
    drawn = cc.Within(box, cc.Pointer(at=(0, 0)))(frame, None)
    whole = cc.Pointer(at=(8, 4))(frame, None)  # the same arrow, clipped at the box
    np.testing.assert_array_equal(drawn[4:16, 8:24], whole[4:16, 8:24])
    assert drawn[4, 8, 0] == 0 and drawn[3, 8, 0] == frame[3, 8, 0]  # the tip at the corner
    assert cc.Within(box, cc.FrameDrop(0.5))(frame, _always(0.0)) is None
    assert cc.Within(box, cc.Gamma(0.3)).name == "gamma +0.3"


def test_within_a_margin_is_the_whole_frames_condition_on_the_part_read():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    part = (slice(40, 56), slice(40, 72))  # what the consumer reads
    box = (16, 16, 96, 64)  # on the 16-pixel grid, a margin of 24 around the part
    for condition in (cc.Jpeg(75), cc.Chroma420(), cc.Chroma422(), cc.WindowOffset(5, -3)):
        whole = condition(frame, None)
        np.testing.assert_array_equal(cc.Within(box, condition)(frame, None)[part], whole[part])
    scale = cc.Within(box, cc.WindowScale(1.1, (24 - 16, 30 - 16)))(frame, None)
    np.testing.assert_array_equal(scale[part], cc.WindowScale(1.1, (24, 30))(frame, None)[part])
