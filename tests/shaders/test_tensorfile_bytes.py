"""Safetensors in memory: the same bytes as the file, readable by the safetensors library."""

import numpy as np
import pytest
from safetensors.numpy import load, save

from shaders.tensorfile import save_tensors, tensors_from_bytes, tensors_to_bytes


def test_bytes_are_the_file_and_interoperate(tmp_path):
    tensors = {"w": np.arange(12, dtype=np.float32).reshape(3, 4), "n": np.array(7, np.int64)}
    raw = tensors_to_bytes(tensors)
    save_tensors(tmp_path / "t.safetensors", tensors)
    assert raw == (tmp_path / "t.safetensors").read_bytes()
    for got in (load(raw), tensors_from_bytes(save(tensors))):
        for name, value in tensors.items():
            np.testing.assert_array_equal(got[name], value)
            assert got[name].dtype == value.dtype


def test_bad_bytes_are_refused_naming_their_source():
    with pytest.raises(ValueError, match="weights.safetensors: too short"):
        tensors_from_bytes(b"\x01", "weights.safetensors")
