"""The SD-card image for the Pi Zero 2 W (arm64), and the overlay tarball for Raspberry Pi OS.

:func:`build_image` runs these steps, each a small function here:

1. ``pip wheel --no-deps`` of the project and ``pip download`` of linuxpy (V4L2 capture; not
   packaged by Debian). The other device dependencies come from Debian packages
   (``python3-numpy``, ``python3-usb``, ``python3-can``, ...), so nothing is pip-installed under
   emulation and the image itself needs no PyPI access.
2. ``mmdebstrap --arch=arm64`` of Debian (trixie: kernel 6.12) with ``linux-image-arm64`` and
   ``raspi-firmware`` (maintainer scripts run under qemu-user-static through binfmt_misc);
   then the capture drivers Debian's kernel lacks, built in the rootfs
   (:func:`build_capture_modules`).
3. The pinfactory overlay (units, udev rules, modules-load, device config, first-boot unit,
   the usb0 network file with systemd-networkd enabled, and the boot config snippet), both
   wheels unpacked into ``/usr/local``, ``fstab``; the boot config kept for Debian's
   raspi-firmware hooks (:func:`kept_boot_config`), the kernel held (:func:`hold_kernel`)
   and ``/etc/machine-id`` left for the first boot to make.
4. The boot partition tree: GPU firmware, the kernel package's device trees, the pinfactory
   device-tree overlays compiled with ``dtc`` (:mod:`firmware.overlays`), kernel, initrd,
   ``config.txt`` and ``cmdline.txt``.
5. The image, without loop mounts: ``mkfs.vfat`` + ``mcopy`` for the FAT partition,
   ``mke2fs -d`` for the root partition, each copied into place, and ``sfdisk`` for the MBR.
6. ``IMAGE.manifest.json``: package versions (``dpkg-query`` on the rootfs), hashes, the
   kernel modules the capture and gadget paths need (found or missing) and the Python imports
   checked in the rootfs under emulation.
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import tarfile
import time
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from firmware.overlays import compile_overlays

log = logging.getLogger(__name__)

DATA = Path(__file__).parent
SECTOR = 512
MIB = 1 << 20
ALIGN = 4 * MIB  # SD cards erase in 4 MiB units; partitions start on them
BOOT_SIZE = 256 * MIB
BOOT_MOUNT = "boot/firmware"
PACKAGES = (
    "linux-image-arm64", "raspi-firmware", "firmware-brcm80211", "systemd-sysv", "udev",
    "kmod", "dbus", "iproute2", "wpasupplicant", "python3", "python3-numpy", "python3-usb",
    "python3-can", "python3-pil", "python3-opengl", "libegl1", "libgles2",
    # Mesa's EGL/GLES driver: vc4 on the Pi's VideoCore, llvmpipe where there is no GPU.
    "libegl-mesa0", "libgl1-mesa-dri", "ca-certificates",
    # media-ctl: links and pad formats of the bcm2835-unicam media graph (V4L2 capture).
    "v4l-utils",
)  # fmt: skip
ZERO_2_W_DTB = "bcm2837-rpi-zero-2-w.dtb"  # upstream name, what upstream_kernel=1 loads
# Gadget (dwc2 UDC, configfs composite, HID and NCM functions) and capture (HDMI-to-CSI-2
# bridge, CSI-2 receiver): the modules the device needs from the kernel package.
REQUIRED_MODULES = ("dwc2", "libcomposite", "usb_f_hid", "usb_f_ncm", "tc358743",
                    "bcm2835-unicam")  # fmt: skip
LINUXPY = "linuxpy==0.25.0"  # the V4L2 binding of the device extra; pure Python
IMPORT_CHECKS = ("linuxpy.video.device", "device.capture")  # run in the rootfs after install
CONSOLE_SCRIPTS = {"pinfactory": "device.command_line:main"}  # pyproject's [project.scripts]
BUNDLE_DIR = "opt/pinfactory/bundle"  # the default of [encoder] bundle in device.toml
IMAGE_BOARD = "Raspberry Pi"  # the board the image and the overlay are for (its device tree)
DEVICE_CONFIG = "etc/pinfactory/device.toml"


@dataclass(frozen=True)
class OverlayEntry:
    """One file (``data``) or symlink (``link``) of the overlay, ``path`` relative to /."""

    path: str
    data: bytes = b""
    mode: int = 0o644
    link: str | None = None


USB0_NETWORK = "etc/systemd/network/20-usb0.network"
#: The journal kept in RAM and capped (journald.conf(5) drop-in; docs/firmware.md, "Logs").
JOURNALD_CONF = "etc/systemd/journald.conf.d/pinfactory.conf"
#: The device runtime's user and groups (sysusers.d(5)); build_image applies it in the rootfs.
SYSUSERS_CONF = "usr/lib/sysusers.d/pinfactory.conf"
#: The units pinfactory installs; pinfactory-gadget.service is started by udev when the USB
#: device controller appears (udev/90-pinfactory.rules), so no target wants it.
UNITS = ("pinfactory-gadget.service", "pinfactory-firstboot.service",
         "pinfactory-device.service")  # fmt: skip
SYSTEMD_UNIT_DIR = "/usr/lib/systemd/system"
#: systemd-networkd enabled as ``systemctl enable`` does from its [Install] section, less
#: systemd-networkd-wait-online.service: usb0 must not hold network-online.target, and the
#: runtime reconnects to its server on its own.
NETWORKD_LINKS = {
    "etc/systemd/system/multi-user.target.wants/systemd-networkd.service":
        f"{SYSTEMD_UNIT_DIR}/systemd-networkd.service",
    "etc/systemd/system/sockets.target.wants/systemd-networkd.socket":
        f"{SYSTEMD_UNIT_DIR}/systemd-networkd.socket",
    "etc/systemd/system/dbus-org.freedesktop.network1.service":
        f"{SYSTEMD_UNIT_DIR}/systemd-networkd.service",
}  # fmt: skip
#: Raspberry Pi OS manages interfaces with NetworkManager: leave usb0 to networkd's file.
NM_UNMANAGED = ("etc/NetworkManager/conf.d/90-pinfactory-usb0.conf",
                b"# pinfactory: usb0 is configured by systemd-networkd (20-usb0.network).\n"
                b"[keyfile]\nunmanaged-devices=interface-name:usb0\n")  # fmt: skip


def _units_wanted() -> list[tuple[str, str]]:
    return [
        ("pinfactory-firstboot.service", "sysinit.target"),
        ("pinfactory-device.service", "multi-user.target"),
    ]


def overlay_entries(bundle: str | Path | None = None,
                    device_config: str | Path | None = None) -> list[OverlayEntry]:
    """The pinfactory files that go on top of a Debian or Raspberry Pi OS system.

    With ``bundle`` and ``device_config`` the overlay carries them too (see
    :func:`device_file_entries`); the given config replaces the example one.
    """
    given = {e.path: e for e in device_file_entries(bundle, device_config)}
    out = [
        OverlayEntry(
            f"{BOOT_MOUNT}/pinfactory-config.txt", (DATA / "boot/config.txt").read_bytes()
        ),
        OverlayEntry(
            f"{BOOT_MOUNT}/pinfactory-firstboot.example.toml",
            (DATA / "pinfactory-firstboot.example.toml").read_bytes(),
        ),
        OverlayEntry(DEVICE_CONFIG, (DATA / "device.example.toml").read_bytes()),
        OverlayEntry(
            "etc/modules-load.d/pinfactory.conf",
            (DATA / "modules-load.d/pinfactory.conf").read_bytes(),
        ),
        OverlayEntry(
            "etc/udev/rules.d/90-pinfactory.rules", (DATA / "udev/90-pinfactory.rules").read_bytes()
        ),
        OverlayEntry(USB0_NETWORK, (DATA / "network/20-usb0.network").read_bytes()),
        OverlayEntry(SYSUSERS_CONF, (DATA / "sysusers.d/pinfactory.conf").read_bytes()),
        OverlayEntry(JOURNALD_CONF, (DATA / "journald.conf.d/pinfactory.conf").read_bytes()),
        OverlayEntry(*NM_UNMANAGED),
        *(OverlayEntry(path, link=target) for path, target in NETWORKD_LINKS.items()),
    ]
    for unit in UNITS:
        out.append(
            OverlayEntry(f"etc/systemd/system/{unit}", (DATA / "systemd" / unit).read_bytes())
        )
    for unit, target in _units_wanted():
        out.append(
            OverlayEntry(
                f"etc/systemd/system/{target}.wants/{unit}", link=f"/etc/systemd/system/{unit}"
            )
        )
    return [given.pop(e.path, e) for e in out] + list(given.values())


def device_file_entries(bundle: str | Path | None,
                        device_config: str | Path | None) -> list[OverlayEntry]:
    """An encoder bundle (verified) and a device config (checked) as overlay entries.

    The bundle's files go under ``/opt/pinfactory/bundle`` exactly as ``Bundle.write`` lays
    them out; the config becomes ``/etc/pinfactory/device.toml``. A bundle that fails its hashes
    or a config that fails the schema raises before anything reaches an image or a tarball.
    """
    out = []
    if bundle is not None:
        import tempfile

        from shaders.bundle import Bundle

        loaded = Bundle.load(bundle)  # verified on the way
        check_bundle_board(loaded.manifest, bundle)
        with tempfile.TemporaryDirectory() as tmp:
            written = loaded.write(tmp)
            out += [OverlayEntry(f"{BUNDLE_DIR}/{f.name}", f.read_bytes())
                    for f in sorted(written.iterdir())]
    if device_config is not None:
        from device.config import load_device_config

        load_device_config(device_config)  # refuse a bad config before it reaches an image
        out.append(OverlayEntry(DEVICE_CONFIG, Path(device_config).read_bytes()))
    return out


def check_bundle_board(manifest: dict, where: str | Path) -> None:
    """Refuse, with one line, a bundle compiled for a profile whose board is not the image's.

    The image boots a Raspberry Pi: a bundle for another board's GPU (a jetson-nano bundle is
    GLSL ES 3.00 for a GLES 3 context, which the Pi's VideoCore IV driver does not offer; an
    llvmpipe bundle has budgets the VideoCore cannot meet) would only fail at the device's
    first run, on the card.
    """
    from shaders.profiles import PROFILES, get_profile

    name = manifest.get("profile")
    profile = get_profile(str(name))
    if IMAGE_BOARD in profile.board_models:
        return
    fits = ", ".join(n for n, p in PROFILES.items() if IMAGE_BOARD in p.board_models)
    raise ValueError(
        f"{where}: bundle profile = {name!r} ({profile.description}, GLES "
        f"{profile.gles_major}) is not for a {IMAGE_BOARD}, the board this image boots; "
        f"export the run with --profile {fits}")


def write_overlay_tarball(out: str | Path, entries: Sequence[OverlayEntry] | None = None) -> Path:
    """A reproducible ``.tar.gz`` of the overlay, to extract at / of Raspberry Pi OS.

    After extracting, append ``/boot/firmware/pinfactory-config.txt`` to ``config.txt`` and run
    ``systemd-sysusers`` (the runtime's user, ``pinfactory``).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    entries = overlay_entries() if entries is None else entries
    with open(out, "wb") as raw:
        # No name and mtime=0 in the gzip header and members: same overlay, same bytes.
        with gzip.GzipFile(filename="", fileobj=raw, mode="wb", mtime=0) as gz:
            with tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
                for e in sorted(entries, key=lambda e: e.path):
                    info = tarfile.TarInfo(e.path)
                    info.uid = info.gid = 0
                    info.uname = info.gname = "root"
                    info.mtime = 0
                    if e.link is not None:
                        info.type, info.linkname, info.mode = tarfile.SYMTYPE, e.link, 0o777
                        tar.addfile(info)
                    else:
                        info.size, info.mode = len(e.data), e.mode
                        tar.addfile(info, io.BytesIO(e.data))
    return out


def apply_overlay(rootfs: str | Path, entries: Iterable[OverlayEntry] | None = None) -> None:
    """Write the overlay into a root directory."""
    root = Path(rootfs)
    for e in overlay_entries() if entries is None else entries:
        p = root / e.path
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.is_symlink() or p.exists():
            p.unlink()
        if e.link is not None:
            p.symlink_to(e.link)
        else:
            p.write_bytes(e.data)
            p.chmod(e.mode)


# --- partition layout -----------------------------------------------------------------------


@dataclass(frozen=True)
class Partition:
    """A partition in 512-byte sectors; ``type`` is the MBR type byte."""

    start: int
    size: int
    type: int
    bootable: bool = False

    @property
    def offset(self) -> int:
        return self.start * SECTOR

    @property
    def nbytes(self) -> int:
        return self.size * SECTOR


@dataclass(frozen=True)
class Layout:
    """The image: a FAT32 boot partition then an ext4 root partition, both 4 MiB aligned."""

    boot: Partition
    root: Partition
    disk_id: int

    @property
    def image_size(self) -> int:
        return self.root.offset + self.root.nbytes

    def partuuid(self, number: int) -> str:
        """PARTUUID of partition ``number`` (1-based) as the kernel names MBR partitions."""
        return f"{self.disk_id:08x}-{number:02d}"


def _align_up(n: int, to: int = ALIGN) -> int:
    return -(-n // to) * to


def compute_layout(root_bytes: int, boot_bytes: int = BOOT_SIZE, disk_id: int = 0) -> Layout:
    """Layout for a root filesystem of ``root_bytes`` (rounded up to the alignment)."""
    if root_bytes <= 0 or boot_bytes < 32 * MIB:
        raise ValueError(f"root_bytes={root_bytes} must be > 0 and boot_bytes >= 32 MiB")
    if not 0 <= disk_id <= 0xFFFFFFFF:
        raise ValueError(f"disk_id=0x{disk_id:x} out of range 0..0xffffffff")
    boot = Partition(ALIGN // SECTOR, _align_up(boot_bytes) // SECTOR, 0x0C, bootable=True)
    root_start = boot.start + boot.size
    root = Partition(root_start, _align_up(root_bytes) // SECTOR, 0x83)
    return Layout(boot, root, disk_id)


def sfdisk_script(layout: Layout) -> str:
    """The ``sfdisk`` input that writes ``layout``'s MBR."""
    lines = [
        "label: dos",
        f"label-id: 0x{layout.disk_id:08x}",
        "unit: sectors",
        f"sector-size: {SECTOR}",
        "",
    ]
    for p in (layout.boot, layout.root):
        lines.append(
            f"start={p.start}, size={p.size}, type={p.type:x}"
            + (", bootable" if p.bootable else "")
        )
    return "\n".join(lines) + "\n"


def root_size_for(tree_bytes: int) -> int:
    """Root partition size for a tree of ``tree_bytes``: 30% + 256 MiB of ext4 headroom."""
    return _align_up(int(tree_bytes * 1.3) + 256 * MIB)


def tree_size(path: str | Path) -> int:
    """Bytes used by the files below ``path`` (symlinks counted as links)."""
    total = 0
    for dirpath, _, files in os.walk(path):
        for n in files:
            total += os.lstat(os.path.join(dirpath, n)).st_size
    return total


# --- boot partition -------------------------------------------------------------------------


IMAGE_BOOT_SNIPPET = "boot/image-config.txt"  # names only the overlays the image ships


# Debian's raspi-firmware rewrites config.txt and cmdline.txt on every kernel or initramfs
# update (/etc/kernel/postinst.d/z50-raspi-firmware, /etc/initramfs/post-update.d/
# z50-raspi-firmware): its own lines (arm_64bit, kernel=, initramfs) then the contents of
# /etc/default/raspi-firmware-custom; cmdline.txt from CONSOLES and ROOTPART in
# /etc/default/raspi-firmware plus /etc/default/raspi-extra-cmdline. The image writes its
# settings there, so the rewritten files keep them (:func:`kept_boot_config`).
RASPI_FIRMWARE_DEFAULTS = "etc/default/raspi-firmware"
RASPI_FIRMWARE_CUSTOM = "etc/default/raspi-firmware-custom"
RASPI_EXTRA_CMDLINE = "etc/default/raspi-extra-cmdline"
CONSOLES = ("serial0,115200", "tty1")
CMDLINE_EXTRA = "rootfstype=ext4 rootwait fsck.repair=yes net.ifnames=0"


def raspi_firmware_custom() -> str:
    """The image's own ``config.txt`` settings, as ``/etc/default/raspi-firmware-custom``.

    ``[all]`` first, since the hook appends this after its own (possibly model-filtered)
    sections; then the upstream kernel and device tree, the serial console and the pinfactory
    snippet (the overlays the image ships).
    """
    return (
        "# pinfactory image: appended to /boot/firmware/config.txt by raspi-firmware's hooks.\n"
        "[all]\n"
        "upstream_kernel=1\n"
        "enable_uart=1\n\n" + (DATA / IMAGE_BOOT_SNIPPET).read_text()
    )


def boot_config(kernel: str, initrd: str) -> str:
    """``config.txt``: 64-bit, the kernel and initrd, then :func:`raspi_firmware_custom`."""
    return (
        "# Generated by pinfactory firmware build; on a kernel update raspi-firmware rewrites\n"
        "# it from /etc/default/raspi-firmware-custom, which holds the lines below [all].\n"
        "arm_64bit=1\n"
        f"kernel={kernel}\n"
        f"initramfs {initrd} followkernel\n\n" + raspi_firmware_custom()
    )


def cmdline(layout: Layout) -> str:
    """``cmdline.txt`` with the root partition by PARTUUID."""
    consoles = " ".join(f"console={c}" for c in CONSOLES)
    return f"{consoles} root=PARTUUID={layout.partuuid(2)} rw {CMDLINE_EXTRA}\n"


def kept_boot_config(layout: Layout, defaults: str = "") -> list[OverlayEntry]:
    """The files raspi-firmware's hooks read, so the boot config survives kernel updates.

    ``defaults`` is the package's ``/etc/default/raspi-firmware`` (a conffile, kept and
    extended: the later shell assignments win when the hook sources it).
    """
    consoles = " ".join(CONSOLES)
    ours = (
        "\n# pinfactory image: cmdline.txt's root and consoles when raspi-firmware rewrites it.\n"
        f"ROOTPART=PARTUUID={layout.partuuid(2)}\n"
        f'CONSOLES="{consoles}"\n'
        'KERNEL_ARCH="arm64"\n'
    )
    return [
        OverlayEntry(RASPI_FIRMWARE_DEFAULTS, (defaults.rstrip("\n") + "\n" + ours).lstrip()
                     .encode()),
        OverlayEntry(RASPI_FIRMWARE_CUSTOM, raspi_firmware_custom().encode()),
        OverlayEntry(RASPI_EXTRA_CMDLINE, (CMDLINE_EXTRA + "\n").encode()),
    ]


#: Held so that ``apt upgrade`` never installs a kernel of a new ABI: the capture modules
#: (build_capture_modules) are built for the image's kernel only, and the image carries no
#: compiler to rebuild them. Updates within the ABI (same modules directory) still install.
KERNEL_HOLD = ("linux-image-arm64",)


def hold_kernel(rootfs: str | Path, run: Callable[..., object] | None = None) -> list[str]:
    """``apt-mark hold`` the kernel metapackage in the rootfs (``run``: how to run a command
    there, default chroot); returns what is held."""
    (run or _chroot)(Path(rootfs), "apt-mark", "hold", *KERNEL_HOLD)
    return list(KERNEL_HOLD)


def first_boot_machine_id(rootfs: str | Path) -> None:
    """``/etc/machine-id`` = "uninitialized": every device makes its own on first boot
    (machine-id(5)), never one shared by all the cards flashed from this image."""
    root = Path(rootfs)
    (root / "etc").mkdir(parents=True, exist_ok=True)
    (root / "etc/machine-id").write_text("uninitialized\n")
    dbus = root / "var/lib/dbus/machine-id"
    if dbus.exists() and not dbus.is_symlink():
        dbus.unlink()


def fstab(layout: Layout) -> str:
    """``/etc/fstab`` for the two partitions."""
    return (
        f"PARTUUID={layout.partuuid(2)} / ext4 rw,noatime 0 1\n"
        f"PARTUUID={layout.partuuid(1)} /{BOOT_MOUNT} vfat rw,noatime,umask=0077 0 2\n"
    )


def _newest(paths: Iterable[Path]) -> Path:
    found = sorted(paths)
    if not found:
        raise RuntimeError("no kernel in the rootfs /boot: did linux-image-arm64 install?")
    return found[-1]


def populate_boot(rootfs: Path, boot_dir: Path, layout: Layout) -> list[str]:
    """Fill ``boot_dir`` from the rootfs; returns the device trees that were found."""
    boot_dir.mkdir(parents=True, exist_ok=True)
    fw = rootfs / "usr/lib/raspi-firmware"
    for f in sorted(fw.glob("*")):
        if f.is_file():
            shutil.copy2(f, boot_dir / f.name)
    kernel = _newest((rootfs / "boot").glob("vmlinuz-*"))
    version = kernel.name.removeprefix("vmlinuz-")
    initrd = rootfs / "boot" / f"initrd.img-{version}"
    shutil.copy2(kernel, boot_dir / kernel.name)
    if not initrd.exists():
        raise RuntimeError(f"{initrd} missing: initramfs-tools did not run")
    shutil.copy2(initrd, boot_dir / initrd.name)
    # All Broadcom device trees, as Debian's raspi-firmware hook does: the firmware picks one.
    dtbs = []
    for src in sorted((rootfs / "usr/lib" / f"linux-image-{version}/broadcom").glob("bcm*.dtb")):
        shutil.copy2(src, boot_dir / src.name)
        dtbs.append(src.name)
    if ZERO_2_W_DTB not in dtbs:
        raise RuntimeError(f"{ZERO_2_W_DTB} not in the kernel package {version}")
    overlays = fw / "overlays"
    if overlays.is_dir():
        shutil.copytree(overlays, boot_dir / "overlays", dirs_exist_ok=True)
    compile_overlays(boot_dir / "overlays")
    (boot_dir / "config.txt").write_text(boot_config(kernel.name, initrd.name))
    (boot_dir / "cmdline.txt").write_text(cmdline(layout))
    for e in overlay_entries():
        if e.path.startswith(BOOT_MOUNT + "/"):
            (boot_dir / e.path.removeprefix(BOOT_MOUNT + "/")).write_bytes(e.data)
    # config.txt includes the image's snippet; this name is the Raspberry Pi OS one.
    (boot_dir / "pinfactory-config.txt").write_bytes((DATA / IMAGE_BOOT_SNIPPET).read_bytes())
    return dtbs


def kernel_modules(rootfs: str | Path, version: str,
                   names: Sequence[str] = REQUIRED_MODULES) -> dict[str, str | None]:
    """Where each of ``names`` lies under ``/usr/lib/modules/VERSION`` (None: not shipped).

    Module names match with ``-`` and ``_`` alike, as modprobe matches them.
    """
    base = Path(rootfs) / "usr/lib/modules" / version
    if not base.is_dir():
        raise RuntimeError(f"no {base}: is kernel {version} installed in the rootfs?")
    found = {}
    for p in sorted(base.rglob("*.ko*")):
        found.setdefault(p.name.split(".ko", 1)[0].replace("-", "_"), str(p.relative_to(base)))
    return {n: found.get(n.replace("-", "_")) for n in names}


# Debian's arm64 kernels (trixie's 6.12.117; 6.18.15 and 7.3.4 in trixie-backports) are
# built without CONFIG_VIDEO_BCM2835_UNICAM and CONFIG_VIDEO_TC358743, so the two capture
# drivers are built from the same version's linux-source, against its linux-headers.
CAPTURE_SOURCES = {
    "bcm2835-unicam": ("drivers/media/platform/broadcom/bcm2835-unicam.c",
                       "drivers/media/platform/broadcom/bcm2835-unicam-regs.h"),
    "tc358743": ("drivers/media/i2c/tc358743.c", "drivers/media/i2c/tc358743_regs.h"),
}  # fmt: skip
CAPTURE_MODULE_DIR = "updates/pinfactory"  # depmod ranks updates/ above kernel/


def _chroot(rootfs: Path, *cmd: str) -> str:
    env = ["DEBIAN_FRONTEND=noninteractive", "LC_ALL=C.UTF-8"]
    return _run(["chroot", str(rootfs), "/usr/bin/env", *env, *cmd], capture=True)


def build_capture_modules(rootfs: str | Path, version: str, kernel_package_version: str,
                          names: Sequence[str] = tuple(CAPTURE_SOURCES)) -> list[str]:
    """Build the capture drivers the kernel package lacks; returns the modules written.

    Installs ``linux-headers-VERSION`` and the matching ``linux-source`` in the rootfs (apt,
    emulated), extracts only the drivers' files with the host's tar, runs kbuild in the
    rootfs, installs the modules under ``updates/pinfactory`` and runs depmod, then purges
    the build packages it installed (and the compiler they pulled in). A module the kernel
    already ships is not built.
    """
    root = Path(rootfs)
    shipped = kernel_modules(root, version, names)
    todo = [n for n in names if shipped[n] is None]
    if not todo:
        return []
    source_pkg = "linux-source-" + ".".join(version.split(".")[:2])
    had = installed_packages(root)
    build_pkgs = [p for p in (f"linux-headers-{version}", f"{source_pkg}={kernel_package_version}",
                              "make") if p.split("=")[0] not in had]  # fmt: skip
    mounts = [(root / "proc", ["-t", "proc", "proc"]), (root / "dev", ["--bind", "/dev"])]
    resolv = root / "etc/resolv.conf"
    own_resolv = not resolv.exists() and not resolv.is_symlink()
    if own_resolv:
        shutil.copy2("/etc/resolv.conf", resolv)
    done = []
    try:
        for target, how in mounts:
            _run(["mount", *how, str(target)])
            done.append(target)
        _chroot(root, "apt-get", "update", "-q")
        _chroot(root, "apt-get", "install", "-y", "-q", "--no-install-recommends", *build_pkgs)
        work = root / "tmp/pinfactory-modules"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        tarball = _newest((root / "usr/src").glob(f"{source_pkg}.tar.*"))
        members = [f"{source_pkg}/{f}" for n in todo for f in CAPTURE_SOURCES[n]]
        _run(["tar", "-xf", str(tarball), "-C", str(work), "--strip-components=1", *members])
        for f in list(work.rglob("*.[ch]")):
            f.rename(work / f.name)
        (work / "Kbuild").write_text("obj-m := " + " ".join(f"{n}.o" for n in todo) + "\n")
        _chroot(root, "make", "-C", f"/usr/src/linux-headers-{version}",
                "M=/tmp/pinfactory-modules", "modules")  # fmt: skip
        dest = root / "usr/lib/modules" / version / CAPTURE_MODULE_DIR
        dest.mkdir(parents=True, exist_ok=True)
        # No debug info, as Debian ships its own modules; strip goes with the compiler below.
        _chroot(root, "strip", "--strip-debug", *(f"/tmp/pinfactory-modules/{n}.ko" for n in todo))
        for n in todo:
            shutil.copy2(work / f"{n}.ko", dest / f"{n}.ko")
        shutil.rmtree(work)
        _chroot(root, "depmod", version)
        _chroot(root, "apt-get", "purge", "-y", "-q", "--autoremove", *(
            p.split("=")[0] for p in build_pkgs))  # fmt: skip
        _chroot(root, "apt-get", "clean")
        return todo
    finally:
        for target in reversed(done):
            _run(["umount", "--lazy", str(target)])
        if own_resolv:
            resolv.unlink(missing_ok=True)


def check_imports(rootfs: str | Path, modules: Sequence[str] = IMPORT_CHECKS) -> dict[str, str]:
    """Import ``modules`` with the rootfs's own python3 (emulated); {module: "ok" or the error}."""
    out = {}
    for m in modules:
        r = subprocess.run(["chroot", str(rootfs), "/usr/bin/python3", "-c", f"import {m}"],
                           capture_output=True, text=True)  # fmt: skip
        out[m] = "ok" if r.returncode == 0 else (r.stderr.strip().splitlines() or ["?"])[-1]
    return out


# --- wheel ----------------------------------------------------------------------------------


def build_wheel(source: str | Path, out_dir: str | Path) -> Path:
    """``pip wheel --no-deps`` of the project; returns the wheel."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out_dir), str(source)])
    return _newest(out_dir.glob("pinfactory-*.whl"))


def python_version(rootfs: str | Path) -> str:
    """The ``3.N`` of the rootfs's system Python."""
    versions = sorted(
        (p.name.removeprefix("python") for p in Path(rootfs).glob("usr/lib/python3.*")),
        key=lambda v: int(v.split(".")[1]),
    )
    if not versions:
        raise RuntimeError(f"no python3 in {rootfs}")
    return versions[-1]


def download_wheel(requirement: str, out_dir: str | Path) -> Path:
    """``pip download --no-deps --only-binary`` of one pinned requirement; returns the wheel."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = requirement.split("==")[0]
    _run([sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "-q",
          "-d", str(out_dir), requirement])  # fmt: skip
    return _newest(out_dir.glob(f"{name}-*.whl"))


def install_wheel(wheel: str | Path, rootfs: str | Path, py: str,
                  scripts: dict[str, str] | None = None) -> list[str]:
    """Unpack a pure wheel into the rootfs's ``/usr/local`` the way pip lays it out.

    Done from the build host: a pure-Python wheel is a zip of the site-packages tree, so
    there is nothing to run under emulation. ``scripts`` are the console scripts to write
    (default: pinfactory's). Returns the files written, relative to rootfs.
    """
    site = Path(rootfs) / f"usr/local/lib/python{py}/dist-packages"
    written = []
    with zipfile.ZipFile(wheel) as zf:
        for name in zf.namelist():
            if name.split("/", 1)[0].endswith(".data"):
                raise RuntimeError(f"{wheel}: data files ({name}) are not supported")
            zf.extract(name, site)
            written.append(f"usr/local/lib/python{py}/dist-packages/{name}")
        dist_info = next(n.split("/")[0] for n in zf.namelist() if n.endswith(".dist-info/RECORD"))
    (site / dist_info / "INSTALLER").write_text("pinfactory-image\n")
    bin_dir = Path(rootfs) / "usr/local/bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    for script, target in (CONSOLE_SCRIPTS if scripts is None else scripts).items():
        module, func = target.split(":")
        path = bin_dir / script
        path.write_text(
            f"#!/usr/bin/python3\nimport sys\nfrom {module} import {func}\nsys.exit({func}())\n"
        )
        path.chmod(0o755)
        written.append(f"usr/local/bin/{script}")
    return written


# --- manifest -------------------------------------------------------------------------------


def parse_dpkg_query(text: str) -> dict[str, str]:
    """``dpkg-query -W -f '${Package}\\t${Version}\\n'`` output -> {package: version}."""
    out = {}
    for row in csv.reader(io.StringIO(text), delimiter="\t"):
        if len(row) == 2 and row[0]:
            out[row[0]] = row[1]
    return out


def installed_packages(rootfs: str | Path) -> dict[str, str]:
    """Package versions of the rootfs, read by the host's dpkg-query from its admindir."""
    text = _run(
        ["dpkg-query", f"--admindir={Path(rootfs) / 'var/lib/dpkg'}", "-W",
         "-f", "${Package}\t${Version}\n"],
        capture=True,
    )  # fmt: skip
    return parse_dpkg_query(text)


def sha256_file(path: str | Path, chunk: int = 4 * MIB) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def manifest_path(image: str | Path) -> Path:
    """``IMAGE.manifest.json`` next to the image."""
    image = Path(image)
    return image.with_name(image.name + ".manifest.json")


def write_manifest(
    image: str | Path,
    packages: dict[str, str],
    layout: Layout,
    *,
    files: dict[str, str] | None = None,
    extra: dict[str, object] | None = None,
) -> Path:
    """Write ``IMAGE.manifest.json``: image size and sha256, partitions, packages, file hashes."""
    image = Path(image)
    doc = {
        "schema": 1,
        "image": {"file": image.name, "size": image.stat().st_size, "sha256": sha256_file(image)},
        "partitions": [
            {
                "number": n,
                "start_sector": p.start,
                "sectors": p.size,
                "type": f"0x{p.type:02x}",
                "partuuid": layout.partuuid(n),
            }
            for n, p in ((1, layout.boot), (2, layout.root))
        ],  # fmt: skip
        "packages": dict(sorted(packages.items())),
        "files": dict(sorted((files or {}).items())),
        **(extra or {}),
    }
    path = manifest_path(image)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


# --- filesystems and assembly ---------------------------------------------------------------


def _run(cmd: Sequence[str], *, capture: bool = False, stdin: str | None = None) -> str:
    log.info("$ %s", " ".join(cmd))
    try:
        pipe = subprocess.PIPE if capture else None
        r = subprocess.run(list(cmd), check=True, text=True, input=stdin, stdout=pipe, stderr=pipe)
    except FileNotFoundError:
        raise RuntimeError(f"{cmd[0]} not found; see firmware.image.check_tools()") from None
    except subprocess.CalledProcessError as e:
        raise RuntimeError(
            f"{cmd[0]} failed with status {e.returncode}: {e.stderr or ''}"
        ) from None
    return r.stdout or ""


TOOLS = {
    "mmdebstrap": "mmdebstrap",
    "qemu-aarch64-static": "qemu-user-static",
    "sfdisk": "fdisk",
    "mkfs.vfat": "dosfstools",
    "mcopy": "mtools",
    "mke2fs": "e2fsprogs",
    "dpkg-query": "dpkg",
    "dtc": "device-tree-compiler",
}


def check_tools(binfmt_dir: str | Path = "/proc/sys/fs/binfmt_misc") -> None:
    """Raise RuntimeError naming the missing tools (and their Debian packages)."""
    missing = sorted(f"{t} ({pkg})" for t, pkg in TOOLS.items() if shutil.which(t) is None)
    if missing:
        raise RuntimeError(f"missing tools: {', '.join(missing)}; apt-get install them")
    if not Path(binfmt_dir, "qemu-aarch64").exists():
        raise RuntimeError(
            f"no qemu-aarch64 in {binfmt_dir}: install binfmt-support and run "
            "update-binfmts --enable qemu-aarch64"
        )


def mmdebstrap_hooks() -> list[str]:
    """``--essential-hook`` options: initramfs-tools set up before the kernel is installed.

    ``MODULES=list`` plus the ``initramfs/pinfactory`` hook (the root-device modules) instead
    of the default ``MODULES=most``: mkinitramfs runs emulated, and copying most of the
    kernel's modules is the slowest step of the build. Neither file belongs to a package, so
    dpkg has no conffile to ask about.
    """
    d = "/etc/initramfs-tools"
    return [
        f'--essential-hook=mkdir -p "$1{d}/hooks" "$1{d}/conf.d" && '
        f'echo MODULES=list > "$1{d}/conf.d/pinfactory.conf"',
        f"--essential-hook=copy-in {DATA / 'initramfs/pinfactory'} {d}/hooks",
    ]


def mmdebstrap(rootfs: Path, suite: str, mirror: str, packages: Sequence[str] = PACKAGES) -> None:
    """Debian arm64 root filesystem into ``rootfs``."""
    _run([
        "mmdebstrap", "--mode=root", "--arch=arm64", "--variant=apt",
        "--components=main,non-free-firmware", f"--include={','.join(packages)}",
        "--aptopt=APT::Install-Recommends \"false\"", *mmdebstrap_hooks(),
        suite, str(rootfs), mirror,
    ])  # fmt: skip


def make_vfat(path: Path, size: int, tree: Path, label: str = "BOOT") -> None:
    """A FAT32 filesystem image of ``size`` bytes holding ``tree``."""
    path.unlink(missing_ok=True)
    _run(["mkfs.vfat", "-F", "32", "-n", label, "-C", str(path), str(size // 1024)])
    items = sorted(str(p) for p in tree.iterdir())
    if items:
        _run(["mcopy", "-i", str(path), "-s", "-p", "-m", *items, "::"])


def make_ext4(path: Path, size: int, tree: Path, label: str = "rootfs") -> None:
    """An ext4 filesystem image of ``size`` bytes populated from ``tree``."""
    path.unlink(missing_ok=True)
    _run(["mke2fs", "-q", "-t", "ext4", "-L", label, "-d", str(tree), "-F", str(path),
          str(size // 1024) + "k"])  # fmt: skip


def copy_into(src: Path, dst: Path, offset: int, chunk: int = 4 * MIB) -> None:
    """Copy ``src`` into ``dst`` at byte ``offset`` without truncating ``dst`` (dd notrunc)."""
    with open(src, "rb") as fi, open(dst, "r+b") as fo:
        fo.seek(offset)
        while block := fi.read(chunk):
            fo.write(block)


def assemble(image: Path, layout: Layout, boot_fs: Path, root_fs: Path) -> None:
    """Write the partition table and both filesystems into ``image``."""
    for fs, part in ((boot_fs, layout.boot), (root_fs, layout.root)):
        if fs.stat().st_size > part.nbytes:
            raise RuntimeError(f"{fs} is larger than its partition ({part.nbytes} bytes)")
    with open(image, "wb") as fh:
        fh.truncate(layout.image_size)
    _run(["sfdisk", "--no-reread", "--no-tell-kernel", "-q", str(image)],
         stdin=sfdisk_script(layout))  # fmt: skip
    copy_into(boot_fs, image, layout.boot.offset)
    copy_into(root_fs, image, layout.root.offset)


def disk_id_for(seed: str) -> int:
    """A stable MBR disk id (so PARTUUIDs) for a build."""
    return int.from_bytes(hashlib.sha256(seed.encode()).digest()[:4], "big") or 1


def build_image(
    out: str | Path,
    *,
    work_dir: str | Path | None = None,
    suite: str = "trixie",
    mirror: str = "http://deb.debian.org/debian",
    wheel: str | Path | None = None,
    source: str | Path = ".",
    keep_work: bool = False,
    reuse_rootfs: bool = False,
    bundle: str | Path | None = None,
    device_config: str | Path | None = None,
) -> Path:
    """Build the SD-card image at ``out`` (and its manifest); returns the image path.

    ``reuse_rootfs`` skips mmdebstrap when the work dir holds a rootfs from an earlier build
    (``keep_work``), for iterating on the later steps. ``bundle`` (a verified encoder bundle
    directory) is installed at /opt/pinfactory/bundle and ``device_config`` replaces
    /etc/pinfactory/device.toml, so the image starts the user's encoder on first boot.
    """
    check_tools()
    entries = overlay_entries(bundle, device_config)  # a bad bundle or config fails here, early
    out = Path(out).resolve()
    work = Path(work_dir or out.with_name(out.name + ".work")).resolve()
    rootfs, boot_dir = work / "rootfs", work / "boot"
    reuse = reuse_rootfs and (rootfs / "var/lib/dpkg/status").exists()
    if rootfs.exists() and not reuse:
        shutil.rmtree(rootfs)
    shutil.rmtree(boot_dir, ignore_errors=True)
    work.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def step(name: str, t0: float) -> None:
        timings[name] = round(time.monotonic() - t0, 1)
        log.info("%s done in %.1f s", name, timings[name])

    t = time.monotonic()
    wheel = Path(wheel) if wheel else build_wheel(source, work / "wheel")
    linuxpy = download_wheel(LINUXPY, work / "wheel")
    step("wheel", t)
    t = time.monotonic()
    if not reuse:
        mmdebstrap(rootfs, suite, mirror)
        step("mmdebstrap", t)

    t = time.monotonic()
    kernel = _newest((rootfs / "boot").glob("vmlinuz-*")).name.removeprefix("vmlinuz-")
    build_capture_modules(rootfs, kernel, installed_packages(rootfs)[f"linux-image-{kernel}"])
    step("capture_modules", t)

    t = time.monotonic()
    layout_seed = f"{suite}:{sha256_file(wheel)}"
    apply_overlay(rootfs, entries)
    _chroot(rootfs, "systemd-sysusers", f"/{SYSUSERS_CONF}")  # the runtime's user, not root
    py = python_version(rootfs)
    install_wheel(wheel, rootfs, py)
    install_wheel(linuxpy, rootfs, py, scripts={})
    (rootfs / "etc/hostname").write_text("pinfactory\n")
    probe = compute_layout(1, disk_id=disk_id_for(layout_seed))
    (rootfs / "etc/fstab").write_text(fstab(probe))
    defaults = rootfs / RASPI_FIRMWARE_DEFAULTS
    apply_overlay(rootfs, kept_boot_config(
        probe, defaults.read_text() if defaults.exists() else ""))  # fmt: skip
    held = hold_kernel(rootfs)
    first_boot_machine_id(rootfs)
    (rootfs / BOOT_MOUNT).mkdir(parents=True, exist_ok=True)
    dtbs = populate_boot(rootfs, boot_dir, probe)
    packages = installed_packages(rootfs)
    modules = kernel_modules(rootfs, kernel)
    imports = check_imports(rootfs)
    layout = compute_layout(root_size_for(tree_size(rootfs)), disk_id=probe.disk_id)
    step("customize", t)

    t = time.monotonic()
    boot_fs, root_fs = work / "boot.vfat", work / "root.ext4"
    make_vfat(boot_fs, layout.boot.nbytes, boot_dir)
    make_ext4(root_fs, layout.root.nbytes, rootfs)
    out.parent.mkdir(parents=True, exist_ok=True)
    assemble(out, layout, boot_fs, root_fs)
    step("assemble", t)
    files = {f"boot/{p.name}": sha256_file(p) for p in sorted(boot_dir.iterdir()) if p.is_file()}
    files.update({f"wheel/{w.name}": sha256_file(w) for w in (wheel, linuxpy)})
    write_manifest(
        out, packages, layout, files=files,
        extra={"suite": suite, "mirror": mirror, "arch": "arm64", "device_trees": dtbs,
               "overlays": sorted(p.name for p in (boot_dir / "overlays").glob("*.dtbo")),
               "kernel": {"version": kernel, "modules": modules, "built_from_source": sorted(
                   n for n, rel in modules.items() if rel and rel.startswith(CAPTURE_MODULE_DIR))},
               "imports": imports, "held_packages": held,
               "python_site": f"/usr/local/lib/python{py}/dist-packages",
               "timings_s": timings},
    )  # fmt: skip
    for p in (boot_fs, root_fs):
        p.unlink()
    if not keep_work:
        shutil.rmtree(work)
    return out
