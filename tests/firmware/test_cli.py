"""``pinfactory firmware`` hooks: parser shape, dispatch, and errors as exceptions."""

import argparse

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


def test_flash_file_target_and_refusal(tmp_path, capsys):
    img, target = tmp_path / "a.img", tmp_path / "card.bin"
    img.write_bytes(b"\x01" * 4096)
    assert cli.run(parse("flash", str(img), "--device", str(target), "--file-target")) == 0
    assert target.read_bytes() == img.read_bytes()
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"wrote {img} to {target}: 4,096 bytes, read back and verified")
    with pytest.raises(ValueError, match="not a block device"):
        cli.run(parse("flash", str(img), "--device", str(target)))
    manifest_path(img).write_text('{"image": {"sha256": "00"}}')
    assert cli.main(["flash", str(img), "--device", str(target), "--file-target"]) == 1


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
