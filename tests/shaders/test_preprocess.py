"""The preprocess step's definition: nearest and area filters, task crops, manifest entry."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shaders.bundle import Bundle
from shaders.compiler import compile_encoder
from shaders.preprocess import (
    CropWindow,
    Preprocess,
    area_bounds,
    bundle_preprocess,
    preprocess_frame,
)
from shaders.spec import PRESETS
from shaders.weights import random_weights

SPEC = PRESETS["miniconv-4"]


def box_mean(frame, crop, out_h, out_w):
    """The area filter written out texel by texel, from the docstring's formulas."""
    out = np.zeros((out_h, out_w, 3), np.int64)
    for y in range(out_h):
        y0 = crop.y + y * crop.height // out_h
        y1 = crop.y + max((y + 1) * crop.height // out_h, y * crop.height // out_h + 1)
        for x in range(out_w):
            x0 = crop.x + x * crop.width // out_w
            x1 = crop.x + max((x + 1) * crop.width // out_w, x * crop.width // out_w + 1)
            box = frame[y0:y1, x0:x1, :3].astype(np.int64)
            n = box.shape[0] * box.shape[1]
            out[y, x] = (box.sum(axis=(0, 1)) + n // 2) // n
    return out


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 120), w=st.integers(1, 120), oh=st.integers(1, 40),
       ow=st.integers(1, 40), data=st.data())
def test_area_filter_is_the_rounded_mean_of_each_box(h, w, oh, ow, data):
    cw, ch = data.draw(st.integers(1, w)), data.draw(st.integers(1, h))
    crop = CropWindow(data.draw(st.integers(0, w - cw)), data.draw(st.integers(0, h - ch)), cw, ch)
    frame = np.random.default_rng(h * w).integers(0, 256, (h, w, 4), np.uint8)
    got = preprocess_frame(frame, oh, ow, crop, "area")
    np.testing.assert_array_equal(got[..., :3], box_mean(frame, crop, oh, ow))
    assert not got[..., 3].any()


@pytest.mark.parametrize("length,out", [(600, 84), (400, 84), (84, 84), (168, 84), (37, 84)])
def test_area_boxes_tile_the_window_when_shrinking(length, out):
    lo, hi = area_bounds(length, 5, out)
    sizes = hi - lo
    if length >= out:
        assert lo[0] == 5 and hi[-1] == 5 + length and (lo[1:] == hi[:-1]).all()
        assert set(sizes) <= {length // out, -(-length // out)}
    else:
        assert (sizes == 1).all()


def test_area_of_a_constant_frame_is_that_constant_and_nearest_is_unchanged():
    frame = np.full((400, 600, 3), 77, np.uint8)
    assert (preprocess_frame(frame, 84, 84, filter="area")[..., :3] == 77).all()
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (400, 600, 3), np.uint8)
    rows = (2 * np.arange(84) + 1) * 400 // 168
    cols = (2 * np.arange(84) + 1) * 600 // 168
    np.testing.assert_array_equal(preprocess_frame(frame, 84, 84)[..., :3],
                                  frame[rows[:, None], cols[None, :]])


def test_a_task_crop_is_placed_in_the_device_window():
    pre = Preprocess("area", CropWindow(0, 150, 600, 180), (400, 600))
    assert pre.window(400, 600) == CropWindow(0, 150, 600, 180)
    assert pre.window(480, 640, CropWindow(20, 30, 600, 400)) == CropWindow(20, 180, 600, 180)
    # A window of another size gets the crop scaled into it.
    assert pre.window(800, 1200) == CropWindow(0, 300, 1200, 360)
    assert Preprocess().window(400, 600, CropWindow(1, 2, 3, 4)) == CropWindow(1, 2, 3, 4)


def test_preprocess_round_trips_and_older_entries_mean_nearest_whole_frame():
    pre = Preprocess("area", CropWindow(0, 150, 600, 180), (400, 600))
    assert Preprocess.from_dict(pre.to_dict()) == pre
    assert Preprocess.from_dict(None) == Preprocess() == Preprocess.from_dict({})
    assert bundle_preprocess({"schema_version": 2}) == (Preprocess(), (1, 1))


@pytest.mark.parametrize("make,match", [
    (lambda: Preprocess("bilinear"), r"filter = 'bilinear': must be one of nearest, area"),
    (lambda: Preprocess("area", CropWindow(0, 0, 10, 10)), r"crop and frame_size go together"),
    (lambda: Preprocess("area", CropWindow(0, 300, 600, 180), (400, 600)),
     r"must lie inside the 600x400 frame"),
    (lambda: Preprocess.from_dict({"filter": "area", "crop": [0, 0, 5]}),
     r"preprocess.crop = \[0, 0, 5\]: must be \[x, y, width, height\]"),
    (lambda: Preprocess.from_dict({"filer": "area"}), r"unknown keys filer"),
    (lambda: preprocess_frame(np.zeros((4, 4, 3), np.uint8), 2, 2, filter="box"),
     r"filter = 'box'"),
])
def test_bad_preprocess_settings_are_refused_naming_the_field(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_the_manifest_records_filter_crop_and_taps_within_the_gles2_budget(tmp_path):
    weights = random_weights(SPEC, np.random.default_rng(0))
    pre = Preprocess("area", CropWindow(0, 0, 600, 400), (400, 600))
    bundle = compile_encoder(SPEC, weights, "pi-zero-2w", preprocess=pre)
    m = Bundle.load(bundle.write(tmp_path / "b")).manifest
    assert m["schema_version"] == 3
    assert m["preprocess"] == {"filter": "area", "crop": [0, 0, 600, 400],
                               "frame_size": [400, 600], "taps": [6, 8]}
    first = m["passes"][0]
    # 400/84 -> 5 rows, but 6 leave room for the window found again drawn 1.1x (440/84)
    assert first["name"] == "preprocess" and first["samples"] == 48 <= 64
    text = bundle.text(first["shader"])
    assert "texelFetch" not in text and "for (int j = 0; j < 6; j++)" in text
    assert "for (int i = 0; i < 8; i++)" in text
    # Where the headroom would pass the budget (672 -> 9 > 8 per axis), the window's own taps.
    tight = Preprocess("area", CropWindow(0, 0, 672, 672), (672, 672))
    assert compile_encoder(SPEC, weights, "pi-zero-2w",
                           preprocess=tight).manifest["preprocess"]["taps"] == [8, 8]
    # Without a known source size the pass takes the whole GLES 2 budget, 8 x 8.
    plain = compile_encoder(SPEC, weights, "pi-zero-2w", preprocess=Preprocess("area"))
    assert plain.manifest["preprocess"]["taps"] == [8, 8]
    assert plain.passes[0]["samples"] == 64
    default = compile_encoder(SPEC, weights, "pi-zero-2w")
    assert default.manifest["preprocess"] == {"filter": "nearest", "crop": None,
                                              "frame_size": None, "taps": [1, 1]}
    assert default.passes[0]["samples"] == 1


def test_an_area_filter_beyond_the_sample_budget_is_refused():
    weights = random_weights(SPEC, np.random.default_rng(0))
    pre = Preprocess("area", CropWindow(0, 0, 1920, 1080), (1080, 1920))
    with pytest.raises(ValueError, match=r"from a 1920x1080 window to 84x84 needs 13x23 = 299 "
                                         r"samples per texel; profile pi-zero-2w allows 64"):
        compile_encoder(SPEC, weights, "pi-zero-2w", preprocess=pre)
    # The same window cropped to the task's band fits.
    band = Preprocess("area", CropWindow(660, 340, 600, 400), (1080, 1920))
    assert compile_encoder(SPEC, weights, "pi-zero-2w", preprocess=band).passes[0]["samples"] == 48
