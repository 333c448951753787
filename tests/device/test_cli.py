"""export -> device encode -> device bench through the real command line."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from shaders.encoder_file import EncoderFile
from shaders.preprocess import CropWindow
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights
from trainer.cli import main


@pytest.fixture()
def run_dir(tmp_path):
    spec = get_preset("miniconv-4")
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0))).save(tmp_path / "run")
    return tmp_path / "run"


def test_export_encode_and_bench(run_dir, tmp_path, capsys):
    bundle = tmp_path / "bundle"
    assert main(["export", str(run_dir), "--profile", "llvmpipe", "--out", str(bundle),
                 "--report", "--frame-size", "400", "400"]) == 0
    report = capsys.readouterr().out
    assert "predicted on llvmpipe" in report and "640,000 for a raw 400x400" in report
    rng = np.random.default_rng(5)
    images = []
    for i in range(3):
        path = tmp_path / f"frame{i}.png"
        Image.fromarray(rng.integers(0, 256, (120, 160, 3), np.uint8)).save(path)
        images.append(path)
    out = tmp_path / "features"
    assert main(["device", "encode", str(bundle), *map(str, images), "--out", str(out),
                 "--crop", "10", "5", "100", "100"]) == 0
    saved = EncoderFile.load(run_dir)
    ref = NumpyExecutor(saved.spec, saved.weights)
    for path in images:
        frame = np.asarray(Image.open(path).convert("RGBA"))
        expected = ref.push_frame(frame, CropWindow(10, 5, 100, 100))
        got = np.load(out / f"{path.stem}.npy")
        assert got.dtype == np.uint8 and (got == expected).mean() >= 0.999
    result = tmp_path / "bench.json"
    assert main(["device", "bench", str(bundle), "--frames", "20", "--json", str(result)]) == 0
    figures = json.loads(result.read_text())
    assert figures["fps_median"] > 0 and len(figures["pass_ms_median"]) == 5


def test_bad_inputs_give_one_line_errors(run_dir, tmp_path, capsys):
    assert main(["export", str(run_dir), "--profile", "pi-9", "--out", str(tmp_path / "b")]) == 2
    assert "profile 'pi-9' is unknown" in capsys.readouterr().err
    assert main(["device", "bench", str(tmp_path / "missing")]) == 2
    assert "bundle manifest not found" in capsys.readouterr().err


def test_no_egl_says_which_packages_provide_it(run_dir, tmp_path):
    bundle = tmp_path / "bundle"
    assert main(["export", str(run_dir), "--profile", "llvmpipe", "--out", str(bundle)]) == 0
    env = dict(os.environ, __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent.json",
               EGL_PLATFORM="surfaceless")
    proc = subprocess.run([sys.executable, "-m", "trainer.cli", "device", "bench", str(bundle),
                           "--frames", "1"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert "libegl1" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
