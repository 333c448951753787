"""The torch UYVY conversions against the numpy reference, byte for byte."""

import numpy as np
import pytest
import torch

from device.capture import colour
from device.capture.source import TestPattern
from trainer.library import uyvy_torch as uyvy

ENCODINGS = [colour.Encoding(m, full) for m in colour.MATRICES for full in (False, True)]
IDS = [f"{e.matrix}-{'full' if e.full_range else 'limited'}" for e in ENCODINGS]


def every_uyvy_group() -> np.ndarray:
    """Every (U, V) pair once with Y0, Y1 spread over 0..255 (both clamps of each channel)."""
    u, v = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    y0 = (u * 7 + v * 13) % 256
    return np.stack([u, y0, v, 255 - y0], axis=-1).astype(np.uint8).reshape(256, 1024)


@pytest.mark.parametrize("encoding", ENCODINGS, ids=IDS)
def test_decode_matches_numpy_exactly(encoding):
    rng = np.random.default_rng(ENCODINGS.index(encoding))
    for buf in (every_uyvy_group(), rng.integers(0, 256, (37, 124), np.uint8)):
        got = uyvy.decode_uyvy(torch.from_numpy(buf), encoding)
        assert got.dtype == torch.uint8
        np.testing.assert_array_equal(got.numpy(), colour.decode_uyvy(buf, encoding))


@pytest.mark.parametrize("encoding", ENCODINGS, ids=IDS)
def test_encode_matches_numpy_exactly(encoding):
    rng = np.random.default_rng(100 + ENCODINGS.index(encoding))
    for rgb in (rng.integers(0, 256, (33, 96, 3), np.uint8), TestPattern(320, 240).image,
                np.stack([*np.meshgrid(np.arange(256), np.arange(256), indexing="ij"),
                          np.full((256, 256), 255)], -1).astype(np.uint8)):
        got = uyvy.rgb_to_uyvy(torch.from_numpy(rgb), encoding)
        np.testing.assert_array_equal(got.numpy(), colour.rgb_to_uyvy(rgb, encoding))


def test_batches_decode_frame_by_frame():
    rng = np.random.default_rng(5)
    batch = rng.integers(0, 256, (2, 3, 10, 40), np.uint8)
    got = uyvy.decode_uyvy(torch.from_numpy(batch)).numpy()
    assert got.shape == (2, 3, 10, 20, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(got[i, j], colour.decode_uyvy(batch[i, j]))
    rgb = rng.integers(0, 256, (4, 8, 16, 3), np.uint8)
    round_trip = uyvy.through_uyvy(torch.from_numpy(rgb)).numpy()
    for i in range(4):
        np.testing.assert_array_equal(
            round_trip[i], colour.decode_uyvy(colour.rgb_to_uyvy(rgb[i])))


def test_limited_range_and_shared_chroma_are_visible():
    """The round trip is not the identity: 4:2:2 chroma blurs colour edges and limited range
    stays exact on greys."""
    grey = torch.full((2, 4, 3), 77, dtype=torch.uint8)
    assert torch.equal(uyvy.through_uyvy(grey), grey)
    edge = torch.tensor([[[255, 0, 0], [0, 0, 255]]], dtype=torch.uint8)
    assert not torch.equal(uyvy.through_uyvy(edge), edge)


def test_bad_tensors_are_refused():
    with pytest.raises(ValueError, match="dtype"):
        uyvy.decode_uyvy(torch.zeros(2, 8, dtype=torch.int32))
    with pytest.raises(ValueError, match="W even"):
        uyvy.decode_uyvy(torch.zeros(2, 6, dtype=torch.uint8))
    with pytest.raises(ValueError, match="W even"):
        uyvy.rgb_to_uyvy(torch.zeros(2, 3, 3, dtype=torch.uint8))
