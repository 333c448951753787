"""What the device sees, for the console: its latest frame, small, the crop outlined, written
beside the metrics file by `device run --thumbnail-every` and replaced, never grown."""

from __future__ import annotations

import types

import numpy as np
import pytest
from PIL import Image

from device.capture.colour import TC358743_UYVY, decode_uyvy, rgb_to_uyvy
from device.capture.source import CapturedFrame, UYVYFrame
from device.command_line import main
from device.metrics import CROP_OUTLINE, LiveMetrics, Thumbnail, small_rgb, thumbnail_path
from device.runtime import RunStats
from shaders.preprocess import CropWindow


def _picture(h=720, w=1280, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), np.uint8)


def test_a_frame_is_subsampled_at_one_step_down_and_across():
    rgb = _picture()
    small = small_rgb(CapturedFrame(rgb, 0, 0.0))
    assert small.shape == (90, 160, 3)
    np.testing.assert_array_equal(small, rgb[::8, ::8])


def test_a_uyvy_frame_is_subsampled_before_it_is_decoded_and_gives_the_same_pixels():
    uyvy = rgb_to_uyvy(_picture(1080, 1920, 1), TC358743_UYVY)
    frame = UYVYFrame(uyvy, TC358743_UYVY, 0, 0.0)
    small = small_rgb(frame)
    assert small.shape == (90, 160, 3)
    np.testing.assert_array_equal(small, decode_uyvy(uyvy, TC358743_UYVY)[::12, ::12])
    assert "pixels" not in vars(frame)  # the whole frame was never decoded


def test_the_thumbnail_outlines_the_crop_and_is_replaced_not_grown(tmp_path):
    path = tmp_path / "pi.frame.png"
    thumb = Thumbnail(path, every_s=60.0)
    black = CapturedFrame(np.zeros((720, 1280, 3), np.uint8), 0, 0.0)
    assert thumb.maybe_write(black, CropWindow(64, 48, 600, 400))
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (90, 160, 3)
    # the crop's edges at 1/8 scale: x 8..82, y 6..55; inside and outside stay black
    assert tuple(image[6, 40]) == CROP_OUTLINE and tuple(image[55, 40]) == CROP_OUTLINE
    assert tuple(image[30, 8]) == CROP_OUTLINE and tuple(image[30, 82]) == CROP_OUTLINE
    assert image[30, 40].max() == 0 and image[80, 120].max() == 0
    assert not thumb.maybe_write(black)  # within its interval: not written again
    assert [p.name for p in tmp_path.iterdir()] == ["pi.frame.png"]  # no temporary left
    with pytest.raises(ValueError, match="thumbnail interval = 0 s: must be > 0"):
        Thumbnail(path, every_s=0)


def test_live_records_name_the_thumbnail_and_the_last_action(tmp_path):
    frame = CapturedFrame(_picture(120, 160), 0, 0.0)
    sink = types.SimpleNamespace(name="log", counters=lambda: {"sent": 3})
    runtime = types.SimpleNamespace(stats=RunStats(decisions=3, actions=3), connected=True,
                                    sink=sink, last_frame=None, crop=None, last_action=None)
    records: list[dict] = []
    thumb = Thumbnail(thumbnail_path(tmp_path / "pi.jsonl"), every_s=1e-6)
    metrics = LiveMetrics(runtime, "pi", records.append, thumbnail=thumb)
    metrics.close()
    assert "thumbnail" not in records[-1]  # no frame yet: no picture named
    runtime.last_frame, runtime.last_action = frame, np.array([0.25, -1.0], np.float32)
    metrics.close()
    assert records[-1]["thumbnail"] == "pi.frame.png"
    assert records[-1]["last_action"] == [0.25, -1.0]
    assert (tmp_path / "pi.frame.png").is_file()


def test_a_thumbnail_needs_the_metrics_file(tmp_path, capsys):
    assert main(["device", "run", "--config", str(tmp_path / "d.toml"),
                 "--thumbnail-every", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pinfactory device run: error: --thumbnail-every 2: needs --metrics FILE "
                   "(the thumbnail goes beside it)"]
