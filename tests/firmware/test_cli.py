"""``pinfactory firmware`` hooks: parser shape, dispatch, and errors as exceptions."""

import argparse
import hashlib
import json
import tarfile

import pytest

from firmware import cli
from firmware.image import manifest_path


def parse(*argv):
    parser = argparse.ArgumentParser(prog="pinfactory firmware")
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_every_action_has_a_parser():
    assert parse("setup", "--config", "d.toml").root is None
    assert parse("rebind", "--config", "d.toml", "--udc-dir", "/x").udc_dir == "/x"
    args = parse("flash", "img", "--device", "/dev/sdz", "--force")
    assert (args.image, args.device, args.force, args.file_target) == (
        "img",
        "/dev/sdz",
        True,
        False,
    )
    assert parse("build", "--overlay-only").overlay_only
    with pytest.raises(SystemExit):
        parse("teardown", "--config", "d.toml", "--udc-dir", "/x")
    for bad in ("0", "2048", "four"):
        with pytest.raises(SystemExit):
            parse("flash", "img", "--device", "/dev/sdz", "--chunk-mib", bad)


def test_build_overlay_only(tmp_path, capsys):
    out = tmp_path / "overlay.tar.gz"
    assert cli.run(parse("build", "--overlay-only", "--out", str(out))) == 0
    size = out.stat().st_size
    assert size > 0
    assert capsys.readouterr().out.strip() == f"wrote {out}: overlay tarball, {size:,} bytes"


def test_build_overlay_only_carries_the_bundle_and_device_config(tmp_path, capsys):
    import numpy as np

    from shaders.bundle import Bundle
    from shaders.compiler import compile_encoder
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    spec = get_preset("miniconv-4")
    bundle = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "pi-zero-2w")
    bundle_dir = bundle.write(tmp_path / "bundle")
    config = tmp_path / "my.toml"
    config.write_text("[actuator]\ntype = 'log'\n")
    out = tmp_path / "overlay.tar.gz"
    argv = ["build", "--overlay-only", "--out", str(out), "--bundle", str(bundle_dir),
            "--device-config", str(config)]
    assert cli.run(parse(*argv)) == 0
    assert capsys.readouterr().out.strip() == (
        f"wrote {out}: overlay tarball, {out.stat().st_size:,} bytes; with bundle {bundle_dir} "
        f"at /opt/pinfactory/bundle and {config} as /etc/pinfactory/device.toml"
    )
    root = tmp_path / "root"
    with tarfile.open(out) as tar:
        tar.extractall(root, filter="tar")
    assert Bundle.load(root / "opt/pinfactory/bundle").manifest == bundle.manifest
    assert (root / "etc/pinfactory/device.toml").read_text() == config.read_text()
    config.write_text("[actuator]\ntype = 'teleport'\n")
    out.unlink()
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "type = 'teleport'" in err[0] and not out.exists()


@pytest.mark.parametrize("profile", ["jetson-nano", "llvmpipe"])
def test_a_bundle_for_another_board_is_refused_before_anything_is_written(tmp_path, capsys,
                                                                           profile):
    import numpy as np

    from shaders.compiler import compile_encoder
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    spec = get_preset("miniconv-4")
    bundle = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), profile)
    bundle_dir = bundle.write(tmp_path / "bundle")
    out = tmp_path / "overlay.tar.gz"
    assert cli.main(["build", "--overlay-only", "--out", str(out), "--bundle",
                     str(bundle_dir)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"bundle profile = '{profile}'" in err[0] and "Raspberry Pi" in err[0]
    assert "--profile pi-zero-2w" in err[0]
    assert not out.exists()


def test_flash_file_target_and_refusal(tmp_path, capsys):
    img, target = tmp_path / "a.img", tmp_path / "card.bin"
    img.write_bytes(b"\x01" * 4096)
    digest = hashlib.sha256(img.read_bytes()).hexdigest()
    argv = ["flash", str(img), "--device", str(target), "--file-target"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"pinfactory firmware flash: refusing {img}: no manifest a.img.manifest.json "
                   "beside it to check it against (--no-manifest to flash it unchecked)")
    assert not target.exists()
    assert cli.run(parse(*argv, "--no-manifest")) == 0
    assert target.read_bytes() == img.read_bytes()
    assert capsys.readouterr().out.strip() == (
        f"wrote {img} to {target}: 4,096 bytes, read back and verified, sha256 {digest} "
        "(no manifest, --no-manifest)"
    )
    manifest_path(img).write_text(json.dumps({"image": {"sha256": digest}}))
    assert cli.run(parse(*argv)) == 0
    line = capsys.readouterr().out.strip()
    assert line.endswith(f"sha256 {digest} (matches a.img.manifest.json)")
    with pytest.raises(ValueError, match="not a block device"):
        cli.run(parse("flash", str(img), "--device", str(target)))
    manifest_path(img).write_text('{"image": {"sha256": "00"}}')
    assert cli.main(argv) == 1
    assert cli.main([*argv, "--no-manifest"]) == 1  # a manifest that is there is still checked


def test_gadget_errors_surface_as_value_errors(tmp_path):
    cfg = tmp_path / "d.toml"
    cfg.write_text("[gadget]\n")
    (tmp_path / "udc").mkdir()
    args = parse(
        "setup", "--config", str(cfg), "--root", str(tmp_path), "--udc-dir", str(tmp_path / "udc")
    )
    with pytest.raises(ValueError, match="no USB device controller"):
        cli.run(args)
    with pytest.raises(FileNotFoundError):
        cli.run(parse("setup", "--config", str(tmp_path / "none.toml")))
