"""configfs gadget setup/teardown on the configfs stand-in; config validation; package data."""

import os
from dataclasses import replace
from pathlib import Path

import pytest

import firmware
from device.config import load_gadget_config
from device.hid.descriptors import ABS_MOUSE, KEYBOARD, REL_MOUSE, HidFunction
from device.usb.identity import (
    REPORT_DESC_MAX,
    GadgetConfig,
    GadgetConfigError,
    check_hid_function,
    gadget_config_from_mapping,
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
    "bMaxPacketSize0", "max_speed", "configs/c.1/bmAttributes",
    "functions/ncm.usb0/qmult", "functions/ncm.usb0/ifname",
    "functions/ncm.usb0/os_desc/interface.ncm/sub_compatible_id",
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
        # Windows: the IAD class codes and the Microsoft OS descriptors that bind UsbNcm.sys
        f"{g}/bDeviceClass": b"0xef\n",
        f"{g}/bDeviceSubClass": b"0x02\n",
        f"{g}/bDeviceProtocol": b"0x01\n",
        f"{g}/os_desc/use": b"1\n",
        f"{g}/os_desc/b_vendor_code": b"0xcd\n",
        f"{g}/os_desc/qw_sign": b"MSFT100\n",
        f"{g}/os_desc/c.1": f"-> {g}/configs/c.1",
        f"{g}/functions/ncm.usb0/os_desc/interface.ncm/compatible_id": b"WINNCM\x00\x00",
        f"{g}/bcdUSB": b"0x0200\n",
        f"{g}/strings/0x409/manufacturer": b"pinfactory\n",
        f"{g}/strings/0x409/product": b"pinfactory edge device\n",
        f"{g}/strings/0x409/serialnumber": b"PF-0042\n",
        f"{g}/configs/c.1/MaxPower": b"500\n",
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
        ("Unlink", f"{g}/os_desc/c.1"),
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
    assert load_gadget_config(DATA / "device.example.toml") == gadget_config_from_mapping({})
    assert load_gadget_config(DATA / "device.example.toml") == GadgetConfig()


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
    """{section: {key: value}}; a key given twice accumulates, as dependency lists do."""
    sections, cur = {}, None
    for ln in (DATA / "systemd" / name).read_text().splitlines():
        if ln.startswith("["):
            cur = sections.setdefault(ln.strip("[]"), {})
        elif "=" in ln and not ln.startswith("#"):
            k, v = ln.split("=", 1)
            cur[k] = f"{cur[k]} {v}" if k in cur else v
    return sections


def test_systemd_units():
    g = _unit("pinfactory-gadget.service")
    assert g["Service"]["Type"] == "oneshot" and g["Service"]["RemainAfterExit"] == "yes"
    assert "network-pre.target" in g["Unit"]["Before"]
    assert "-m firmware setup" in g["Service"]["ExecStart"]
    assert "-m firmware teardown" in g["Service"]["ExecStop"]
    d = _unit("pinfactory-device.service")
    assert "pinfactory-gadget.service" in d["Unit"]["After"]
    # a gadget that fails or comes late must not keep the runtime down for the boot
    assert "pinfactory-gadget.service" not in d["Unit"].get("Requires", "")
    assert "pinfactory-gadget.service" not in d["Unit"].get("BindsTo", "")
    assert "pinfactory-gadget.service" in d["Unit"]["Wants"].split()
    assert d["Service"]["Restart"] == "on-failure"
    assert d["Service"]["Type"] == "notify" and d["Service"]["WatchdogSec"] == "5s"


def test_udev_names_follow_hidg_order_of_default_config():
    rules = (DATA / "udev/90-pinfactory.rules").read_text()
    for i, (_, f) in enumerate(GadgetConfig().hid_functions):
        assert f'KERNEL=="hidg{i}", SYMLINK+="pinfactory/hid-{f.name}"' in rules
    assert rules.count('SYMLINK+="pinfactory/capture"') == 2
    assert 'ATTR{name}=="unicam-image"' in rules


UDC_DEVICE = "sys-subsystem-udc-pinfactory.device"


def _udev_rules():
    """Each rule line of the pinfactory rules as {key op: value}."""
    import re

    out = []
    for ln in (DATA / "udev/90-pinfactory.rules").read_text().splitlines():
        if ln.strip() and not ln.startswith("#"):
            out.append({f"{k}{op}": v for k, op, v in
                        re.findall(r'([A-Z_]+(?:\{[^}]*\})?)\s*(==|!=|\+=|=)\s*"([^"]*)"', ln)})
    return out


def test_gadget_starts_when_its_udc_appears_never_before():
    (rule,) = [r for r in _udev_rules() if r.get("SUBSYSTEM==") == "udc"]
    assert rule["TAG+="] == "systemd"  # only a systemd-tagged device pulls in SYSTEMD_WANTS
    assert rule["ENV{SYSTEMD_WANTS}+="] == "pinfactory-gadget.service"
    # the alias is the device unit the gadget binds to (systemd.device(5))
    assert rule["ENV{SYSTEMD_ALIAS}+="] == "/sys/subsystem/udc/pinfactory"
    assert "ACTION==" not in rule  # the tag must stay on change events too
    g = _unit("pinfactory-gadget.service")
    assert UDC_DEVICE in g["Unit"]["BindsTo"].split()
    assert UDC_DEVICE in g["Unit"]["After"].split()
    assert "WantedBy" not in g.get("Install", {})  # no target starts it before the UDC
    from firmware import image

    paths = {e.path for e in image.overlay_entries()}
    assert "etc/systemd/system/pinfactory-gadget.service" in paths
    assert not any(p.endswith(".wants/pinfactory-gadget.service") for p in paths)


def test_serial_comes_from_the_soc_so_macs_differ_per_device(tmp_path, monkeypatch):
    from device.usb import identity

    def board(name, dt=None, cpuinfo=None, machine_id=None):
        d = tmp_path / name
        d.mkdir()
        if dt is not None:
            (d / "serial-number").write_bytes(dt)
        (d / "cpuinfo").write_text(cpuinfo or "processor\t: 0\n")
        if machine_id is not None:
            (d / "machine-id").write_text(machine_id)
        return [str(d / "serial-number")], str(d / "cpuinfo"), str(d / "machine-id")

    a = board("a", dt=b"00000000a1b2c3d4\x00")
    b = board("b", cpuinfo="Hardware\t: BCM2835\nSerial\t\t: 00000000deadbeef\nModel\t: Pi\n")
    c = board("c", dt=b"0000000000000000\x00", machine_id="0123456789abcdef0123456789abcdef\n")
    assert identity.soc_serial(*a[:2]) == "00000000a1b2c3d4"
    assert identity.soc_serial(*b[:2]) == "00000000deadbeef"
    assert identity.soc_serial(*c[:2]) is None  # all zeros: no serial
    serials = [identity.default_serial(*x) for x in (a, b, c)]
    assert len(serials[2]) == 16 and len(set(serials)) == 3
    assert identity.default_serial(*board("d")) == identity.FALLBACK_SERIAL
    configs = []
    for x in (a, b):
        monkeypatch.setattr(identity, "default_serial", lambda x=x: identity.soc_serial(*x[:2]))
        configs.append(GadgetConfig())
    assert [cfg.serial for cfg in configs] == ["00000000a1b2c3d4", "00000000deadbeef"]
    macs = [ncm_macs(cfg.serial_number) for cfg in configs]
    assert macs[0][0] != macs[1][0] and macs[0][1] != macs[1][1]
    assert GadgetConfig(serial="PF-0042").serial == "PF-0042"  # a configured one wins


def test_default_max_power_is_what_the_board_may_draw():
    assert GadgetConfig().max_power_ma == 500
    ops = gadget.plan(GadgetConfig(serial="x"), "u")
    assert gadget.WriteAttr("usb_gadget/pinfactory/configs/c.1/MaxPower", b"500\n") in ops


def test_windows_binds_ncm_through_os_descriptors(sysfs):
    root, udc = sysfs
    fs = configfs.StandInConfigFs(root, ["3f980000.usb"])
    gadget.setup(CONFIG, root, udc, fs=fs)
    g = "usb_gadget/pinfactory"
    assert fs.read(f"{g}/os_desc/use") == b"1\n"
    assert fs.read(f"{g}/os_desc/qw_sign") == b"MSFT100\n"
    assert fs.read(f"{g}/os_desc/b_vendor_code") == b"0xcd\n"
    assert fs.readlink(f"{g}/os_desc/c.1") == f"{g}/configs/c.1"
    assert fs.read(f"{g}/functions/ncm.usb0/os_desc/interface.ncm/compatible_id")[:6] == b"WINNCM"
    assert fs.read(f"{g}/bDeviceClass") == b"0xef\n"
    # rebind sees the same gadget as built: every value reads back as written
    assert gadget.is_built(fs, "pinfactory", gadget.plan(CONFIG, "3f980000.usb"))
    hid_only = gadget.plan(GadgetConfig(serial="x", functions=["keyboard"]), "u")
    assert not any("os_desc" in getattr(op, "path", "") for op in hid_only)


def test_setup_without_a_gadget_table_uses_the_defaults(sysfs, tmp_path, capsys):
    root, udc = sysfs
    path = tmp_path / "device.toml"
    path.write_text("[server]\nhost = '192.168.7.1'\n")  # what `device init-config` writes
    assert load_gadget_config(path) == GadgetConfig()
    assert main(["setup", "--config", str(path), "--root", str(root), "--udc-dir", str(udc)]) == 0
    g = root / "usb_gadget/pinfactory"
    assert (g / "UDC").read_text() == "3f980000.usb\n"
    assert sorted(p.name for p in (g / "functions").iterdir()) == [
        "hid.usb0", "hid.usb1", "hid.usb2", "ncm.usb0"]
