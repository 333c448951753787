import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from shaders.tensorfile import load_tensors, save_tensors


def test_files_interoperate_with_the_safetensors_library(tmp_path):
    rng = np.random.default_rng(0)
    tensors = {"a.weight": rng.normal(size=(4, 3, 2, 2)).astype(np.float32),
               "b": np.arange(7, dtype=np.int64), "c": np.array(3.5, dtype=np.float32)}
    save_tensors(tmp_path / "ours.safetensors", tensors)
    theirs = load_file(tmp_path / "ours.safetensors")
    save_file(tensors, tmp_path / "theirs.safetensors")
    ours = load_tensors(tmp_path / "theirs.safetensors")
    for name, value in tensors.items():
        np.testing.assert_array_equal(theirs[name], value)
        np.testing.assert_array_equal(ours[name], value)


def test_truncated_or_garbled_files_are_refused(tmp_path):
    path = tmp_path / "w.safetensors"
    save_tensors(path, {"w": np.ones((10, 10), np.float32)})
    data = path.read_bytes()
    path.write_bytes(data[:-8])
    with pytest.raises(ValueError, match="offsets .* do not match shape"):
        load_tensors(path)
    path.write_bytes(b"\xff" * 16)
    with pytest.raises(ValueError, match="header length"):
        load_tensors(path)
