"""``pinfactory devices`` through its add_arguments/run hooks, on the emulated backend."""

import argparse
import json
import subprocess
import sys

import pytest
import usb.core

from device.usb import cli

CONFIG = """
[gadget]
serial = "PF-0042"
bcd_device = 0x0102
functions = ["keyboard", "abs-mouse", "ncm"]
"""


def parse(*argv):
    parser = argparse.ArgumentParser(prog="pinfactory devices")
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "device.toml"
    path.write_text(CONFIG)
    return path


def test_lists_an_emulated_gadget(config, capsys):
    assert cli.run(parse("--emulated", str(config))) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("1d6b:0104 bus 001 address 001 serial=PF-0042 firmware=1.02")
    assert lines[1] == "  interface 0 alt 0: HID subclass=1 protocol=1 keyboard"
    assert lines[2].startswith("  interface 1 alt 0: HID subclass=0 protocol=0")
    assert any("CDC subclass=13" in ln for ln in lines)
    assert len(lines) == 1 + 2 + 1 + 2  # two HID, NCM control, NCM data alts 0 and 1


def test_json_output(config, capsys):
    cli.run(parse("--emulated", str(config), "--json"))
    dev = json.loads(capsys.readouterr().out)
    assert dev["serial"] == "PF-0042" and dev["firmware_version"] == "1.02"
    assert [i["cls"] for i in dev["interfaces"]][:2] == [3, 3]


def test_id_filter_and_no_devices(config, capsys):
    cli.run(parse("--emulated", str(config), "--product-id", "beef"))
    assert capsys.readouterr().out == "no pinfactory devices attached\n"
    with pytest.raises(SystemExit):
        parse("--vendor-id", "xyz")


def test_missing_libusb_is_one_clear_error(monkeypatch):
    def no_backend(**kwargs):
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(RuntimeError, match="install libusb-1.0"):
        cli.run(parse())


def test_bad_config_is_a_value_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[gadget]\nvendor_id = 0\n")
    with pytest.raises(ValueError, match=r"\[gadget\] vendor_id = 0: expected an integer 0x0001"):
        cli.run(parse("--emulated", str(bad)))


def test_cli_modules_import_nothing_heavy():
    code = (
        "import sys, firmware.cli, device.usb.cli; "
        "print(sorted(m for m in ('usb', 'can', 'torch', 'gymnasium', 'firmware.image') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
