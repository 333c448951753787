"""Image build parts that need no Debian mirror: overlay, layout, sfdisk, manifest, wheel."""

import json
import shutil
import subprocess
import tarfile
import zipfile

import pytest

from firmware import image
from firmware.image import MIB, SECTOR, compute_layout, sfdisk_script

UNITS = ["pinfactory-device.service", "pinfactory-firstboot.service", "pinfactory-gadget.service"]


def test_overlay_tarball_contents_and_reproducibility(tmp_path):
    a = image.write_overlay_tarball(tmp_path / "a.tar.gz")
    b = image.write_overlay_tarball(tmp_path / "b.tar.gz")
    assert a.read_bytes() == b.read_bytes()
    with tarfile.open(a) as tar:
        members = {m.name: m for m in tar.getmembers()}
        assert {
            "boot/firmware/pinfactory-config.txt",
            "boot/firmware/pinfactory-firstboot.example.toml",
            "etc/pinfactory/device.toml",
            "etc/modules-load.d/pinfactory.conf",
            "etc/udev/rules.d/90-pinfactory.rules",
            *(f"etc/systemd/system/{u}" for u in UNITS),
        } <= set(members)
        wants = members["etc/systemd/system/sysinit.target.wants/pinfactory-firstboot.service"]
        assert wants.issym()
        assert wants.linkname == "/etc/systemd/system/pinfactory-firstboot.service"
        assert members["etc/systemd/system/multi-user.target.wants/pinfactory-device.service"]
        assert "etc/systemd/system/sysinit.target.wants/pinfactory-gadget.service" not in members
        assert all(m.uid == 0 and m.mtime == 0 for m in members.values())
        snippet = tar.extractfile("boot/firmware/pinfactory-config.txt").read().decode()
        assert "dtoverlay=dwc2,dr_mode=peripheral" in snippet
        unit = tar.extractfile("etc/systemd/system/pinfactory-firstboot.service").read().decode()
        assert "-m firmware.firstboot" in unit


def test_apply_overlay_into_a_root_dir(tmp_path):
    image.apply_overlay(tmp_path)
    image.apply_overlay(tmp_path)  # idempotent: existing links and files replaced
    link = tmp_path / "etc/systemd/system/sysinit.target.wants/pinfactory-firstboot.service"
    assert link.is_symlink()
    assert (tmp_path / "etc/pinfactory/device.toml").read_bytes() == (
        image.DATA / "device.example.toml"
    ).read_bytes()


def test_layout_is_aligned_and_sized():
    layout = compute_layout(root_bytes=1000 * MIB + 1, disk_id=0xDEADBEEF)
    assert layout.boot.start * SECTOR == 4 * MIB and layout.boot.nbytes == 256 * MIB
    assert layout.boot.type == 0x0C and layout.boot.bootable
    assert layout.root.start == layout.boot.start + layout.boot.size
    assert layout.root.nbytes == 1004 * MIB  # rounded up to 4 MiB
    assert layout.image_size == (4 + 256 + 1004) * MIB
    assert layout.partuuid(2) == "deadbeef-02"
    with pytest.raises(ValueError, match="boot_bytes"):
        compute_layout(10 * MIB, boot_bytes=MIB)


def test_sfdisk_script_text():
    layout = compute_layout(root_bytes=64 * MIB, boot_bytes=64 * MIB, disk_id=0x1234)
    assert sfdisk_script(layout) == (
        "label: dos\nlabel-id: 0x00001234\nunit: sectors\nsector-size: 512\n\n"
        "start=8192, size=131072, type=c, bootable\n"
        "start=139264, size=131072, type=83\n"
    )


def test_boot_files_name_the_root_partition():
    layout = compute_layout(64 * MIB, disk_id=0xA1B2C3D4)
    assert "root=PARTUUID=a1b2c3d4-02 " in image.cmdline(layout)
    assert image.fstab(layout).splitlines()[1].startswith("PARTUUID=a1b2c3d4-01 /boot/firmware")
    cfg = image.boot_config("vmlinuz-6.1.0-1-arm64", "initrd.img-6.1.0-1-arm64")
    assert "kernel=vmlinuz-6.1.0-1-arm64\n" in cfg and "arm_64bit=1" in cfg
    assert "initramfs initrd.img-6.1.0-1-arm64 followkernel" in cfg
    assert "dtoverlay=pinfactory-dwc2\n" in cfg and "dtoverlay=pinfactory-tc358743\n" in cfg


def test_manifest_records_hashes_and_packages(tmp_path):
    img = tmp_path / "x.img"
    img.write_bytes(b"abc")
    text = "python3\t3.11.2-1+b1\nraspi-firmware\t1:1.20230405-1\n\n"
    packages = image.parse_dpkg_query(text)
    assert packages == {"python3": "3.11.2-1+b1", "raspi-firmware": "1:1.20230405-1"}
    layout = compute_layout(MIB, disk_id=1)
    path = image.write_manifest(img, packages, layout, files={"boot/a": "00"}, extra={"k": 1})
    doc = json.loads(path.read_text())
    assert path.name == "x.img.manifest.json"
    assert doc["image"] == {
        "file": "x.img",
        "size": 3,
        "sha256": "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
    }
    assert doc["packages"]["python3"] == "3.11.2-1+b1" and doc["k"] == 1
    assert [p["partuuid"] for p in doc["partitions"]] == ["00000001-01", "00000001-02"]


def test_install_wheel_lays_out_dist_packages_and_script(tmp_path):
    whl = tmp_path / "pinfactory-0.1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        zf.writestr("firmware/__init__.py", "")
        zf.writestr("pinfactory-0.1.0.dist-info/RECORD", "")
    root = tmp_path / "root"
    for v in ("3.9", "3.11"):
        (root / f"usr/lib/python{v}").mkdir(parents=True)
    py = image.python_version(root)
    assert py == "3.11"
    image.install_wheel(whl, root, py)
    site = root / "usr/local/lib/python3.11/dist-packages"
    assert (site / "firmware/__init__.py").exists()
    assert (site / "pinfactory-0.1.0.dist-info/INSTALLER").exists()
    script = (root / "usr/local/bin/pinfactory").read_text()
    assert script.startswith("#!/usr/bin/python3\n") and "from device.command_line import main" in script  # noqa: E501


def test_install_wheel_without_scripts_writes_only_the_package(tmp_path):
    whl = tmp_path / "linuxpy-0.25.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        zf.writestr("linuxpy/__init__.py", "")
        zf.writestr("linuxpy-0.25.0.dist-info/RECORD", "")
    written = image.install_wheel(whl, tmp_path, "3.13", scripts={})
    assert written == ["usr/local/lib/python3.13/dist-packages/linuxpy/__init__.py",
                       "usr/local/lib/python3.13/dist-packages/linuxpy-0.25.0.dist-info/RECORD"]
    assert not (tmp_path / "usr/local/bin/pinfactory").exists()


def test_kernel_modules_found_and_missing_by_either_spelling(tmp_path):
    base = tmp_path / "usr/lib/modules/6.12.117+deb13-arm64/kernel/drivers"
    for rel in ("usb/dwc2/dwc2.ko.xz", "usb/gadget/libcomposite.ko.xz",
                "usb/gadget/function/usb_f_hid.ko.xz", "media/i2c/tc358743.ko.xz",
                "media/platform/broadcom/bcm2835-unicam.ko.xz"):  # fmt: skip
        (base / rel).parent.mkdir(parents=True, exist_ok=True)
        (base / rel).write_bytes(b"")
    found = image.kernel_modules(tmp_path, "6.12.117+deb13-arm64")
    assert list(found) == list(image.REQUIRED_MODULES)
    assert found["bcm2835-unicam"] == "kernel/drivers/media/platform/broadcom/bcm2835-unicam.ko.xz"
    assert found["usb_f_ncm"] is None  # not shipped: named, not dropped
    with pytest.raises(RuntimeError, match="6.1.0-9-arm64"):
        image.kernel_modules(tmp_path, "6.1.0-9-arm64")


def test_capture_modules_the_kernel_ships_are_not_built(tmp_path):
    base = tmp_path / "usr/lib/modules/6.12.117+deb13-arm64/kernel/drivers/media"
    for rel in ("i2c/tc358743.ko.xz", "platform/broadcom/bcm2835-unicam.ko.xz"):
        (base / rel).parent.mkdir(parents=True, exist_ok=True)
        (base / rel).write_bytes(b"")
    # Nothing to build: no apt, no chroot, no mounts (this test runs unprivileged too).
    assert image.build_capture_modules(tmp_path, "6.12.117+deb13-arm64", "6.12.117-1") == []
    assert set(image.CAPTURE_SOURCES) <= set(image.REQUIRED_MODULES)


def test_missing_tools_are_named(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(RuntimeError, match=r"mmdebstrap \(mmdebstrap\)"):
        image.check_tools(tmp_path)


@pytest.mark.skipif(
    not all(shutil.which(t) for t in ("sfdisk", "mkfs.vfat", "mcopy", "mke2fs")),
    reason="needs fdisk, dosfstools, mtools, e2fsprogs",
)
def test_assemble_a_small_image_without_loop_mounts(tmp_path):
    boot_dir, root_dir = tmp_path / "boot", tmp_path / "root"
    boot_dir.mkdir()
    (boot_dir / "config.txt").write_text("arm_64bit=1\n")
    (root_dir / "etc").mkdir(parents=True)
    (root_dir / "etc/hostname").write_text("pf\n")
    layout = compute_layout(root_bytes=8 * MIB, boot_bytes=40 * MIB, disk_id=0xCAFE)
    boot_fs, root_fs, img = tmp_path / "b.vfat", tmp_path / "r.ext4", tmp_path / "pf.img"
    image.make_vfat(boot_fs, layout.boot.nbytes, boot_dir)
    image.make_ext4(root_fs, layout.root.nbytes, root_dir)
    image.assemble(img, layout, boot_fs, root_fs)
    dump = subprocess.run(["sfdisk", "--json", str(img)], capture_output=True, text=True)
    table = json.loads(dump.stdout)["partitiontable"]
    assert table["id"] == "0x0000cafe"
    assert [(p["start"], p["size"], p["type"]) for p in table["partitions"]] == [
        (layout.boot.start, layout.boot.size, "c"),
        (layout.root.start, layout.root.size, "83"),
    ]
    # mtools reads the FAT partition straight out of the image at its offset.
    out = subprocess.run(
        ["mtype", "-i", f"{img}@@{layout.boot.offset}", "::config.txt"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout == "arm_64bit=1\n"
    with open(img, "rb") as fh:
        fh.seek(layout.root.offset + 1024 + 0x38)
        assert fh.read(2) == b"\x53\xef"  # ext4 superblock magic at its place in partition 2


def fake_rootfs(root, dtbs=("bcm2837-rpi-zero-2-w.dtb", "bcm2837-rpi-3-b.dtb")):
    v = "6.1.0-9-arm64"
    for rel in ("usr/lib/raspi-firmware/start.elf", f"boot/vmlinuz-{v}", f"boot/initrd.img-{v}"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(rel.encode())
    broadcom = root / f"usr/lib/linux-image-{v}/broadcom"
    broadcom.mkdir(parents=True)
    for d in dtbs:
        (broadcom / d).write_bytes(b"dtb")
    return root


@pytest.mark.skipif(shutil.which("dtc") is None,
                    reason="needs dtc (apt-get install device-tree-compiler)")  # fmt: skip
def test_populate_boot_from_a_rootfs(tmp_path):
    rootfs, boot = fake_rootfs(tmp_path / "root"), tmp_path / "boot"
    layout = compute_layout(64 * MIB, disk_id=0xABCDEF01)
    dtbs = image.populate_boot(rootfs, boot, layout)
    assert dtbs == ["bcm2837-rpi-3-b.dtb", "bcm2837-rpi-zero-2-w.dtb"]
    assert {p.name for p in boot.iterdir()} >= {
        "start.elf", "vmlinuz-6.1.0-9-arm64", "initrd.img-6.1.0-9-arm64", "config.txt",
        "cmdline.txt", "pinfactory-config.txt", "pinfactory-firstboot.example.toml", *dtbs,
    }  # fmt: skip
    assert "kernel=vmlinuz-6.1.0-9-arm64" in (boot / "config.txt").read_text()
    assert sorted(p.name for p in (boot / "overlays").iterdir()) == [
        "pinfactory-dwc2.dtbo", "pinfactory-tc358743.dtbo",
    ]  # fmt: skip
    assert (boot / "overlays/pinfactory-dwc2.dtbo").read_bytes()[:4] == b"\xd0\x0d\xfe\xed"
    assert (boot / "pinfactory-config.txt").read_bytes() == (
        image.DATA / image.IMAGE_BOOT_SNIPPET
    ).read_bytes()
    assert "PARTUUID=abcdef01-02" in (boot / "cmdline.txt").read_text()
    other = fake_rootfs(tmp_path / "other", dtbs=("bcm2837-rpi-3-b.dtb",))
    with pytest.raises(RuntimeError, match="bcm2837-rpi-zero-2-w.dtb not in"):
        image.populate_boot(other, tmp_path / "boot2", layout)


def test_initramfs_hook_is_installed_by_mmdebstrap(tmp_path):
    hook = image.DATA / "initramfs/pinfactory"
    assert hook.stat().st_mode & 0o111
    assert subprocess.run(["sh", "-n", str(hook)]).returncode == 0
    assert subprocess.run(["sh", str(hook), "prereqs"], capture_output=True).returncode == 0
    mkdir, copy = image.mmdebstrap_hooks()
    assert copy == f"--essential-hook=copy-in {hook} /etc/initramfs-tools/hooks"
    # The first hook is shell that mmdebstrap runs with the rootfs as $1.
    subprocess.run(["sh", "-c", mkdir.removeprefix("--essential-hook="), "sh", str(tmp_path)],
                   check=True)  # fmt: skip
    assert (tmp_path / "etc/initramfs-tools/conf.d/pinfactory.conf").read_text() == "MODULES=list\n"


@pytest.fixture
def bundle_dir(tmp_path):
    import numpy as np

    from shaders.compiler import compile_encoder
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    spec = get_preset("miniconv-4")
    bundle = compile_encoder(spec, random_weights(spec, np.random.default_rng(0)), "pi-zero-2w")
    return bundle.write(tmp_path / "bundle")


def test_device_files_install_a_verified_bundle_and_a_checked_config(tmp_path, bundle_dir):
    from shaders.bundle import Bundle

    config = tmp_path / "device.toml"
    config.write_text("[encoder]\nbundle = '/opt/pinfactory/bundle'\n[actuator]\ntype = 'log'\n")
    rootfs = tmp_path / "rootfs"
    image.apply_overlay(rootfs, image.overlay_entries(bundle_dir, config))
    installed = Bundle.load(rootfs / "opt/pinfactory/bundle")
    assert installed.manifest["content_hash"] == Bundle.load(bundle_dir).manifest["content_hash"]
    assert (rootfs / "etc/pinfactory/device.toml").read_text() == config.read_text()
    assert (rootfs / "etc/systemd/system/pinfactory-device.service").exists()
    (bundle_dir / "vertex.glsl").write_text("edited")
    config.write_text("[encoder]\nexecutor = 'cuda'\n")
    with pytest.raises(ValueError, match="vertex.glsl"):
        image.device_file_entries(bundle_dir, None)
    with pytest.raises(ValueError, match="executor = 'cuda'"):
        image.device_file_entries(None, config)


def test_a_given_config_replaces_the_example_and_every_path_is_written_once(tmp_path, bundle_dir):
    config = tmp_path / "device.toml"
    config.write_text("[actuator]\ntype = 'log'\n")
    entries = image.overlay_entries(bundle_dir, config)
    paths = [e.path for e in entries]
    assert len(paths) == len(set(paths))
    (toml,) = [e for e in entries if e.path == image.DEVICE_CONFIG]
    assert toml.data == config.read_bytes()
    bundle_files = sorted(p for p in paths if p.startswith(image.BUNDLE_DIR + "/"))
    assert bundle_files == sorted(f"{image.BUNDLE_DIR}/{f.name}" for f in bundle_dir.iterdir())
    assert [e.path for e in image.overlay_entries()] == [
        p for p in paths if not p.startswith(image.BUNDLE_DIR + "/")
    ]


def _ini(text):
    """{section: {key: [values]}} of a systemd-style file."""
    out, cur = {}, None
    for ln in text.splitlines():
        ln = ln.strip()
        if ln.startswith("["):
            cur = out.setdefault(ln.strip("[]"), {})
        elif "=" in ln and not ln.startswith("#"):
            k, v = ln.split("=", 1)
            cur.setdefault(k, []).append(v)
    return out


def test_built_tree_configures_usb0_with_no_manual_step(tmp_path):
    import ipaddress

    image.apply_overlay(tmp_path)
    net = _ini((tmp_path / "etc/systemd/network/20-usb0.network").read_text())
    assert net["Match"]["Name"] == ["usb0"]  # f_ncm's ifname usb%d: the first is usb0
    (address,) = net["Network"]["Address"]
    iface = ipaddress.ip_interface(address)
    assert str(iface.ip) == "192.168.7.2"
    assert net["Network"]["DHCPServer"] == ["yes"]
    # the pool counts from the network address: it holds exactly the documented server address
    dhcp = net["DHCPServer"]
    first = iface.network.network_address + int(dhcp["PoolOffset"][0])
    pool = [first + i for i in range(int(dhcp["PoolSize"][0]))]
    assert [str(a) for a in pool] == ["192.168.7.1"]
    assert iface.ip not in pool
    readme = (image.DATA.parent / "README.md").read_text()
    assert "--server 192.168.7.1:7600" in readme  # where the docs put the server
    assert dhcp["EmitRouter"] == ["no"] and dhcp["EmitDNS"] == ["no"]  # host's routes untouched
    assert net["Link"]["RequiredForOnline"] == ["no"]
    # networkd enabled (its [Install]: WantedBy=multi-user.target, Also= the socket)
    for link, target in image.NETWORKD_LINKS.items():
        assert (tmp_path / link).is_symlink() and str((tmp_path / link).readlink()) == target
    assert "unmanaged-devices=interface-name:usb0" in (
        tmp_path / image.NM_UNMANAGED[0]).read_text()  # fmt: skip
    rules = (tmp_path / "etc/udev/rules.d/90-pinfactory.rules").read_text()
    assert 'SUBSYSTEM=="udc"' in rules and "SYSTEMD_WANTS" in rules
    assert not (tmp_path / "etc/systemd/system/sysinit.target.wants/pinfactory-gadget.service"
                ).exists()  # fmt: skip


def _settings(text):
    return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


def raspi_firmware_hook(root, kernel, initrd):
    """What Debian's /etc/kernel/postinst.d/z50-raspi-firmware writes after a kernel update:
    its own lines, then /etc/default/raspi-firmware-custom appended; cmdline.txt from
    CONSOLES and ROOTPART (sourced from /etc/default/raspi-firmware) and raspi-extra-cmdline."""
    env = subprocess.run(
        ["sh", "-c", '. "$1"; printf "%s\\n%s\\n" "$ROOTPART" "$CONSOLES"', "sh",
         str(root / image.RASPI_FIRMWARE_DEFAULTS)],
        capture_output=True, text=True, check=True).stdout.splitlines()  # fmt: skip
    rootpart, consoles = env
    config = (f"# Do not modify this file!\narm_64bit=1\n[all]\nkernel={kernel}\n"
              f"initramfs {initrd} followkernel\n"
              + (root / image.RASPI_FIRMWARE_CUSTOM).read_text())  # fmt: skip
    extra = (root / image.RASPI_EXTRA_CMDLINE).read_text().strip()
    cons = " ".join(f"console={c}" for c in consoles.split())
    return config, f"{cons} root={rootpart} rw {extra}\n"


def test_boot_config_is_kept_across_kernel_updates(tmp_path):
    layout = compute_layout(64 * MIB, disk_id=0xA1B2C3D4)
    shipped = "# Defaults for raspi-firmware\n#ROOTPART=/dev/mmcblk0p2\nCONSOLES=auto\n"
    image.apply_overlay(tmp_path, image.kept_boot_config(layout, shipped))
    kernel, initrd = "vmlinuz-6.12.99-arm64", "initrd.img-6.12.99-arm64"
    config, cmd = raspi_firmware_hook(tmp_path, kernel, initrd)
    built = image.boot_config("vmlinuz-6.12.9-arm64", "initrd.img-6.12.9-arm64")
    keep = [ln for ln in _settings(built) if not ln.startswith(("kernel=", "initramfs "))]
    assert set(keep) <= set(_settings(config))  # every setting of the built config.txt
    for line in ("dtoverlay=pinfactory-dwc2", "dtoverlay=pinfactory-tc358743",
                 "upstream_kernel=1", "enable_uart=1"):  # fmt: skip
        assert line in _settings(config)
    # the rewritten cmdline.txt boots the same root with the same options
    assert sorted(cmd.split()) == sorted(image.cmdline(layout).split())
    assert "root=PARTUUID=a1b2c3d4-02" in cmd
    defaults = (tmp_path / image.RASPI_FIRMWARE_DEFAULTS).read_text()
    assert defaults.startswith("# Defaults for raspi-firmware\n")  # the conffile kept


def test_kernel_is_held_and_machine_id_left_for_first_boot(tmp_path):
    calls = []
    held = image.hold_kernel(tmp_path, run=lambda root, *cmd: calls.append((root, cmd)))
    assert held == ["linux-image-arm64"] and set(held) <= set(image.PACKAGES)
    assert calls == [(tmp_path, ("apt-mark", "hold", "linux-image-arm64"))]
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc/machine-id").write_text("0123456789abcdef0123456789abcdef\n")
    (tmp_path / "var/lib/dbus").mkdir(parents=True)
    (tmp_path / "var/lib/dbus/machine-id").write_text("0123456789abcdef0123456789abcdef\n")
    image.first_boot_machine_id(tmp_path)
    assert (tmp_path / "etc/machine-id").read_text() == "uninitialized\n"
    assert not (tmp_path / "var/lib/dbus/machine-id").exists()
