"""configfs gadget setup/teardown on the configfs stand-in; config validation; package data."""

import os
from dataclasses import replace
from pathlib import Path

import pytest

import firmware
from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE, HidFunction
from device.usb.identity import (
    REPORT_DESC_MAX,
    GadgetConfig,
    GadgetConfigError,
    check_hid_function,
    gadget_config_from_mapping,
    load_gadget_config,
    ncm_macs,
)
from firmware import configfs, gadget
from firmware.cli import main

DATA = Path(firmware.__file__).parent
CONFIG = GadgetConfig(serial="PF-0042")


@pytest.fixture
def sysfs(tmp_path):
    root, udc = tmp_path / "configfs", tmp_path / "udc"
    root.mkdir()
    (udc / "3f980000.usb").mkdir(parents=True)
    return root, udc


def tree(root: Path) -> dict[str, bytes | str]:
    out: dict[str, bytes | str] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + str(Path(os.readlink(p)).relative_to(root))
            elif p.is_file():
                out[rel] = p.read_bytes()
    return out


def no_gadget_left(root: Path) -> bool:
    """Only the (empty) usb_gadget subsystem directory remains, as on a fresh configfs."""
    return os.listdir(root) == ["usb_gadget"] and os.listdir(root / "usb_gadget") == []


#: Attribute files the kernel makes on mkdir that the gadget leaves at their defaults.
KERNEL_DEFAULTS = {
    "bDeviceClass", "bDeviceSubClass", "bDeviceProtocol", "bMaxPacketSize0", "max_speed",
    "os_desc/use", "os_desc/b_vendor_code", "os_desc/qw_sign", "configs/c.1/bmAttributes",
    "functions/ncm.usb0/qmult", "functions/ncm.usb0/ifname",
    "functions/ncm.usb0/max_segment_size", "functions/hid.usb0/no_out_endpoint",
    *(f"functions/hid.usb{i}/dev" for i in range(3)),
}  # fmt: skip


def test_setup_writes_exactly_the_expected_files(sysfs):
    root, udc = sysfs
    gadget.setup(CONFIG, root, udc)
    g = "usb_gadget/pinfactory"
    host, dev = ncm_macs("PF-0042")
    expected = {
        f"{g}/idVendor": b"0x1d6b\n",
        f"{g}/idProduct": b"0x0104\n",
        f"{g}/bcdDevice": b"0x0100\n",
        f"{g}/bcdUSB": b"0x0200\n",
        f"{g}/strings/0x409/manufacturer": b"pinfactory\n",
        f"{g}/strings/0x409/product": b"pinfactory edge device\n",
        f"{g}/strings/0x409/serialnumber": b"PF-0042\n",
        f"{g}/configs/c.1/MaxPower": b"250\n",
        f"{g}/configs/c.1/strings/0x409/configuration": b"pinfactory HID+NCM\n",
        f"{g}/functions/ncm.usb0/host_addr": f"{host}\n".encode(),
        f"{g}/functions/ncm.usb0/dev_addr": f"{dev}\n".encode(),
        f"{g}/configs/c.1/ncm.usb0": f"-> {g}/functions/ncm.usb0",
        f"{g}/UDC": b"3f980000.usb\n",
    }
    for i, f in enumerate((KEYBOARD, ABS_MOUSE, REL_MOUSE)):
        d = f"{g}/functions/hid.usb{i}"
        expected |= {
            f"{d}/protocol": f"{f.protocol}\n".encode(),
            f"{d}/subclass": f"{f.subclass}\n".encode(),
            f"{d}/report_length": f"{f.report_length}\n".encode(),
            f"{d}/report_desc": f.report_desc,
            f"{g}/configs/c.1/hid.usb{i}": f"-> {d}",
        }
        if f is not KEYBOARD:
            expected[f"{d}/no_out_endpoint"] = b"1\n"
    got = tree(root)
    assert {k: got[k] for k in expected if k in got} == expected
    assert set(got) - set(expected) == {f"{g}/{a}" for a in KERNEL_DEFAULTS}
    gadget.teardown(CONFIG, root)
    assert no_gadget_left(root)


def test_macs_are_stable_local_unicast_and_distinct():
    host, dev = ncm_macs("PF-0042")
    assert ncm_macs("PF-0042") == (host, dev) and host != dev
    assert ncm_macs("PF-0043")[0] != host
    for mac in (host, dev):
        assert int(mac[:2], 16) & 0x03 == 0x02


def test_teardown_follows_the_kernels_order(sysfs):
    root, udc = sysfs
    gadget.setup(CONFIG, root, udc)
    steps = gadget.teardown(CONFIG, root)
    g = "usb_gadget/pinfactory"
    assert [(type(s).__name__, s.path) for s in steps] == [
        ("Unbind", f"{g}/UDC"),
        ("Unlink", f"{g}/configs/c.1/ncm.usb0"),
        ("Unlink", f"{g}/configs/c.1/hid.usb2"),
        ("Unlink", f"{g}/configs/c.1/hid.usb1"),
        ("Unlink", f"{g}/configs/c.1/hid.usb0"),
        ("RmDir", f"{g}/configs/c.1/strings/0x409"),
        ("RmDir", f"{g}/configs/c.1"),
        ("RmDir", f"{g}/functions/ncm.usb0"),
        ("RmDir", f"{g}/functions/hid.usb2"),
        ("RmDir", f"{g}/functions/hid.usb1"),
        ("RmDir", f"{g}/functions/hid.usb0"),
        ("RmDir", f"{g}/strings/0x409"),
        ("RmDir", g),
    ]
    assert no_gadget_left(root)


def test_setup_failure_rolls_back(sysfs):
    root, udc = sysfs

    class Full(configfs.StandInConfigFs):
        def write(self, path, data):
            if path.endswith("hid.usb1/report_desc"):
                raise OSError(28, "No space left on device")
            super().write(path, data)

    with pytest.raises(OSError, match="No space left"):
        gadget.setup(CONFIG, root, udc, fs=Full(root))
    assert no_gadget_left(root)


def test_rebind_after_host_reset(sysfs):
    root, udc = sysfs
    gadget.setup(CONFIG, root, udc)
    (root / "usb_gadget/pinfactory/UDC").write_text("\n")  # host reset left it unbound
    assert gadget.rebind(CONFIG, root, udc) == "3f980000.usb"
    assert (root / "usb_gadget/pinfactory/UDC").read_text() == "3f980000.usb\n"
    gadget.teardown(CONFIG, root)
    assert gadget.rebind(CONFIG, root, udc) == "3f980000.usb"  # a missing gadget is built
    assert (root / "usb_gadget/pinfactory/UDC").read_text() == "3f980000.usb\n"


def test_no_udc_or_wrong_udc_writes_nothing(sysfs, tmp_path):
    root, _ = sysfs
    with pytest.raises(GadgetConfigError, match="no USB device controller"):
        gadget.setup(CONFIG, root, tmp_path / "missing")
    with pytest.raises(GadgetConfigError, match="'fe980000.usb' not found"):
        gadget.setup(replace(CONFIG, udc="fe980000.usb"), root, sysfs[1])
    assert list(root.iterdir()) == []


def test_existing_gadget_is_kept_when_replace_is_off(sysfs):
    root, udc = sysfs
    gadget.setup(CONFIG, root, udc)
    before = tree(root)
    with pytest.raises(GadgetConfigError, match="already exists"):
        gadget.setup(CONFIG, root, udc, replace=False)
    assert tree(root) == before


def test_hid_only_gadget_has_no_ncm(sysfs):
    root, udc = sysfs
    gadget.setup(GadgetConfig(functions=["rel-mouse"]), root, udc)
    funcs = sorted(p.name for p in (root / "usb_gadget/pinfactory/functions").iterdir())
    assert funcs == ["hid.usb0"]
    assert (root / "usb_gadget/pinfactory/functions/hid.usb0/report_desc").read_bytes() == (
        REL_MOUSE.report_desc
    )


def test_temp_dir_is_a_stand_in(tmp_path):
    assert isinstance(configfs.open_configfs(tmp_path), configfs.StandInConfigFs)
    assert not configfs.is_configfs(tmp_path)


@pytest.mark.parametrize(
    "table,match",
    [
        ({"functions": ["keyboard", "joystick"]},
         r"\[gadget\] functions\[1\] = 'joystick': expected one of 'keyboard', 'abs-mouse'"),
        ({"functions": ["ncm", "ncm"]}, "lists a name twice"),
        ({"functions": []}, "functions is empty"),
        ({"functions": "keyboard"}, "expected a list of strings"),
        ({"vendor_id": 0x10000}, r"vendor_id = 65536: expected an integer 0x0001\.\.0xffff"),
        ({"product_id": 0}, "product_id = 0: expected an integer"),
        ({"vendor_id": "0x1d6b"}, "vendor_id = '0x1d6b': expected an integer"),
        ({"bcd_device": 0x010A}, "not binary-coded decimal"),
        ({"serial": ""}, "serial = '': expected a string 1..126 characters"),
        ({"manufacturer": "x" * 127}, "1..126 characters"),
        ({"max_power_ma": 900}, r"max_power_ma = 900: expected an integer 0\.\.500"),
        ({"name": "../evil"}, "name = '../evil': expected a name of 1..64"),
        ({"colour": "red"}, r"\[gadget\] colour: unknown key; known: name, vendor_id"),
    ],
)
def test_bad_config_is_rejected_and_nothing_written(sysfs, tmp_path, table, match):
    root, udc = sysfs
    path = tmp_path / "bad.toml"
    body = "\n".join(f"{k} = {_toml(v)}" for k, v in table.items())
    path.write_text(f"[gadget]\n{body}\n")
    with pytest.raises(GadgetConfigError, match=match):
        load_gadget_config(path)
    assert main(["setup", "--config", str(path), "--root", str(root), "--udc-dir", str(udc)]) == 1
    assert list(root.iterdir()) == []


def _toml(v):
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return str(v)


def test_descriptor_limits():
    big = HidFunction("big", b"\x00" * (REPORT_DESC_MAX + 1), 8, 0, 0)
    with pytest.raises(GadgetConfigError, match="report_desc is 4097 bytes, limit 4096"):
        check_hid_function(big)
    check_hid_function(replace(big, report_desc=b"\x00" * REPORT_DESC_MAX))
    with pytest.raises(GadgetConfigError, match=r"report_length=65 out of range 1\.\.64"):
        check_hid_function(replace(KEYBOARD, report_length=65))


def test_cli_setup_and_teardown_with_example_config(sysfs, capsys):
    root, udc = sysfs
    args = ["--config", str(DATA / "device.example.toml"), "--root", str(root)]
    assert main(["setup", *args, "--udc-dir", str(udc)]) == 0
    assert (root / "usb_gadget/pinfactory/UDC").read_text() == "3f980000.usb\n"
    assert main(["teardown", *args]) == 0
    assert no_gadget_left(root)
    assert main(["setup", "--config", str(root / "none.toml"), "--root", str(root)]) == 1
    assert "none.toml" in capsys.readouterr().err


def test_example_config_is_the_default_config():
    assert load_gadget_config(DATA / "device.example.toml") == gadget_config_from_mapping(
        {"serial": GadgetConfig().serial}
    )


def test_boot_config_and_modules():
    lines = (DATA / "boot/config.txt").read_text().splitlines()
    settings = {ln for ln in lines if ln and not ln.startswith("#")}
    assert settings == {
        "dtoverlay=dwc2,dr_mode=peripheral",
        "dtoverlay=tc358743",
        "dtoverlay=vc4-kms-v3d,cma-128",
        "gpu_mem=128",
    }
    mods = (DATA / "modules-load.d/pinfactory.conf").read_text().split("\n")
    assert [m for m in mods if m and not m.startswith("#")] == ["dwc2", "libcomposite"]


def _unit(name):
    sections, cur = {}, None
    for ln in (DATA / "systemd" / name).read_text().splitlines():
        if ln.startswith("["):
            cur = sections.setdefault(ln.strip("[]"), {})
        elif "=" in ln and not ln.startswith("#"):
            k, v = ln.split("=", 1)
            cur[k] = v
    return sections


def test_systemd_units():
    g = _unit("pinfactory-gadget.service")
    assert g["Service"]["Type"] == "oneshot" and g["Service"]["RemainAfterExit"] == "yes"
    assert "network-pre.target" in g["Unit"]["Before"]
    assert "-m firmware setup" in g["Service"]["ExecStart"]
    assert "-m firmware teardown" in g["Service"]["ExecStop"]
    d = _unit("pinfactory-device.service")
    assert "pinfactory-gadget.service" in d["Unit"]["After"]
    assert d["Service"]["Restart"] == "on-failure"
    assert d["Service"]["Type"] == "notify" and d["Service"]["WatchdogSec"] == "5s"


def test_udev_names_follow_hidg_order_of_default_config():
    rules = (DATA / "udev/90-pinfactory.rules").read_text()
    for i, (_, f) in enumerate(GadgetConfig().hid_functions):
        assert f'KERNEL=="hidg{i}", SYMLINK+="pinfactory/hid-{f.name}"' in rules
    assert rules.count('SYMLINK+="pinfactory/capture"') == 2
    assert 'ATTR{name}=="unicam-image"' in rules
