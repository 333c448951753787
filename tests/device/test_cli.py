"""export -> device encode -> device bench through the real command line."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from device.command_line import main
from shaders.encoder_file import EncoderFile
from shaders.preprocess import CropWindow
from shaders.reference import NumpyExecutor
from shaders.spec import get_preset
from shaders.weights import random_weights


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
    proc = subprocess.run([sys.executable, "-m", "device.command_line", "device", "bench",
                           str(bundle),
                           "--frames", "1"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert "libegl1" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_init_config_writes_a_commented_config_that_loads(tmp_path, capsys):
    from device.config import load_device_config

    default = tmp_path / "default.toml"
    assert main(["device", "init-config", "--out", str(default)]) == 0
    cfg = load_device_config(default)
    assert (cfg.capture.type, cfg.actuator.type, cfg.server.port) == ("v4l2", "hid", 7600)
    assert default.read_text().count("\n#") > 10  # every table is explained
    local = tmp_path / "local.toml"
    assert main(["device", "init-config", "--out", str(local), "--server", "10.0.0.2:7700",
                 "--device-id", "pi-07", "--key-file", "device.key", "--bundle", "b/cp",
                 "--executor", "numpy", "--images", "a.png", "b.png", "--actuator", "log",
                 "--decisions", "20"]) == 0
    assert f"wrote {local}" in capsys.readouterr().out
    cfg = load_device_config(local)
    assert (cfg.server.host, cfg.server.port, cfg.server.device_id) == ("10.0.0.2", 7700, "pi-07")
    assert (cfg.server.key_file, cfg.encoder.bundle, cfg.encoder.executor) == (
        "device.key", "b/cp", "numpy")
    assert (cfg.capture.type, cfg.capture.paths) == ("files", ["a.png", "b.png"])
    assert (cfg.actuator.type, cfg.control.decisions) == ("log", 20)


def test_starter_files_are_not_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "device.toml"
    out.write_text("# mine\n")
    assert main(["device", "init-config", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"pinfactory device init-config: error: {out} exists; give --force to replace it"
    assert out.read_text() == "# mine\n"
    assert main(["device", "init-config", "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("# device.toml")
    shot = tmp_path / "shot.png"
    shot.write_bytes(b"x")
    assert main(["device", "screenshot", "--source", "emulated", "--out", str(shot)]) == 2
    assert "exists; give --force" in capsys.readouterr().err and shot.read_bytes() == b"x"


def test_screenshot_from_the_emulated_and_file_sources(tmp_path, capsys):
    shot = tmp_path / "shot.png"
    assert main(["device", "screenshot", "--source", "emulated", "--mode", "320x200",
                 "--out", str(shot)]) == 0
    assert capsys.readouterr().out.strip() == (f"wrote {shot}: one 320x200 frame from the "
                                               "emulated source")
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (200, 320, 3)
    assert len({tuple(p) for p in pixels[0]}) == 7  # seven colour bars on the top row
    rng = np.random.default_rng(1)
    source = tmp_path / "in.png"
    Image.fromarray(rng.integers(0, 256, (30, 40, 3), np.uint8)).save(source)
    copy = tmp_path / "copy.png"
    assert main(["device", "screenshot", "--source", "files", "--images", str(source),
                 "--out", str(copy)]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(copy).convert("RGB")),
                                  np.asarray(Image.open(source).convert("RGB")))


@pytest.mark.parametrize("argv, message", [
    (["device", "screenshot", "--source", "files", "--out", "x.png"],
     "--source files needs image files"),
    (["device", "screenshot", "--source", "files", "--images", "nope.png", "--out", "x.png"],
     "nope.png: image not found"),
    (["device", "screenshot", "--source", "x11", "--display", ":97", "--out", "x.png"],
     "X display :97: cannot grab"),
    (["device", "screenshot", "--source", "emulated", "--mode", "10x", "--out", "x.png"],
     "display mode '10x'"),
    (["device", "init-config", "--server", "localhost"], "argument --server: 'localhost' is "
                                                         "not HOST:PORT"),
    (["device", "init-config", "--server", "pi:99999"], "port 99999 is outside the allowed"),
    (["device", "bench", "b", "--frames", "0"], "argument --frames: 0 is outside"),
])
def test_device_mistakes_are_one_line(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's own errors
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.png").exists()


def test_export_does_not_write_over_a_bundle_without_force(run_dir, tmp_path, capsys):
    bundle = tmp_path / "bundle"
    argv = ["export", str(run_dir), "--profile", "llvmpipe", "--out", str(bundle)]
    assert main(argv) == 0
    manifest = (bundle / "manifest.json").read_text()
    assert capsys.readouterr().out.startswith(f"wrote {bundle}: 6 passes for llvmpipe")
    assert main(argv) == 2
    assert capsys.readouterr().err.strip() == (
        f"pinfactory export: error: --out {bundle}: holds an earlier bundle; give --force to "
        "write over it, or another --out")
    assert main([*argv, "--force"]) == 0 and (bundle / "manifest.json").read_text() == manifest


def test_device_toml_shows_the_schema_defaults(tmp_path):
    import re

    from device.config import DeviceConfig, load_device_config
    from device.run_command import device_toml

    text = device_toml()
    assert "# key_file =" in text  # the schema's default: no key, an open server
    # uncommenting every shown default gives the same config as leaving them out
    examples = ("server_hostname", "crop", "mode = \"1280")
    shown = "\n".join(re.sub(r"^# (\w+ = )", r"\1", line)
                      if not any(e in line for e in examples) else line
                      for line in text.splitlines())
    (tmp_path / "plain.toml").write_text(text)
    (tmp_path / "shown.toml").write_text(shown)
    assert shown.count("\n# ") < text.count("\n# ")
    defaults = DeviceConfig()
    plain, uncommented = (load_device_config(tmp_path / n) for n in ("plain.toml", "shown.toml"))
    for table in ("server", "encoder", "capture", "control", "actuator"):
        keys = vars(getattr(defaults, table))
        if table == "server":
            keys = {k: v for k, v in keys.items() if k != "key_file"}
        for key, value in keys.items():
            assert getattr(getattr(plain, table), key) == value, (table, key)
            assert getattr(getattr(uncommented, table), key) == value, (table, key)


@pytest.mark.parametrize("parse, text, value", [
    ("port_number", "0", 0), ("port_number", "65535", 65535), ("host_port", "pi:7600",
                                                                ("pi", 7600)),
    ("host_port", "[::1]:7600", ("::1", 7600)), ("positive_int", "1", 1),
    ("non_negative_int", "0", 0), ("non_negative_float", "2.5", 2.5),
])
def test_shared_argument_types_accept(parse, text, value):
    from device import options

    assert getattr(options, parse)(text) == value


@pytest.mark.parametrize("parse, text, message", [
    ("port_number", "65536", "port 65536 is outside the allowed range [0, 65535]"),
    ("port_number", "76OO", "'76OO' is not an integer"),
    ("host_port", "pi:0", "'pi:0': port 0 is outside the allowed range [1, 65535]"),
    ("host_port", ":7600", "':7600' is not HOST:PORT"),
    ("positive_int", "0", "0 is outside the allowed range >= 1"),
    ("non_negative_int", "-3", "-3 is outside the allowed range >= 0"),
    ("non_negative_float", "inf", "inf is outside the allowed range [0, inf)"),
    ("non_negative_float", "fast", "'fast' is not a number"),
])
def test_shared_argument_types_refuse_naming_value_and_limit(parse, text, message):
    import argparse

    from device import options

    with pytest.raises(argparse.ArgumentTypeError) as info:
        getattr(options, parse)(text)
    assert str(info.value) == message
