"""``pinfactory firmware flash IMAGE --device DEV``: write an image to an SD card and verify it.

Before anything is written the target is checked (see :func:`check_target`): a block device
that is mounted (itself or any of its partitions, ``/proc/mounts``), used as swap
(``/proc/swaps``), held by another block device (``/sys/block/DISK/holders`` and each
partition's ``holders``: dm-crypt, LVM, md RAID, any device-mapper target), holds ``/`` or
``/boot``, or is not removable is refused unless ``force``; anything that is not a block
device is refused unless ``allow_file`` names it as a regular-file target. A block device is
then opened with ``O_EXCL``, so the kernel itself refuses it (``EBUSY``) while anything has it
mounted or claimed, whatever ``force`` says. The image must have an
``IMAGE.manifest.json`` beside it (as ``firmware build`` writes) whose sha256 it matches; without
``require_manifest`` (``--no-manifest``) an image with none is flashed unchecked. A compressed
file or an archive (the overlay tarball) is refused either way: it is not a disk image. The
write goes in chunks with a progress bar, is fsynced, the page cache is dropped and the written
bytes are read back and hashed.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import stat
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from firmware.image import manifest_path, sha256_file

SYSTEM_MOUNTS = ("/", "/boot", "/boot/firmware", "/boot/efi")


def _unescape(field: str) -> str:
    # The kernel writes space, tab, newline and backslash in mount fields as \ooo.
    return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), field)


def mounts(proc_mounts: str | Path = "/proc/mounts") -> list[tuple[str, str]]:
    """(source, mount point) pairs from a mounts table."""
    out = []
    for line in Path(proc_mounts).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 2:
            out.append((_unescape(parts[0]), _unescape(parts[1])))
    return out


def disk_of(dev_path: str | Path, sys_root: str | Path = "/sys") -> str:
    """The whole-disk name (``sdb``, ``mmcblk0``) of a block device node or partition node."""
    rdev = os.stat(dev_path).st_rdev
    return disk_of_devnum(os.major(rdev), os.minor(rdev), sys_root)


def disk_of_devnum(major: int, minor: int, sys_root: str | Path = "/sys") -> str:
    """The whole-disk name for a ``major:minor`` via ``/sys/dev/block``."""
    node = Path(os.path.realpath(Path(sys_root) / "dev/block" / f"{major}:{minor}"))
    if not node.exists():
        raise RuntimeError(f"{major}:{minor} is not in {sys_root}/dev/block")
    return node.parent.name if (node / "partition").exists() else node.name


def swaps(proc_swaps: str | Path = "/proc/swaps") -> list[str]:
    """The swap areas in use (device or file paths) from a swaps table; none if unreadable."""
    try:
        lines = Path(proc_swaps).read_text().splitlines()[1:]  # a header line first
    except OSError:
        return []
    return [_unescape(line.split()[0]) for line in lines if line.split()]


def holders(name: str, sys_root: str | Path = "/sys") -> list[str]:
    """What holds the block device ``name`` (a disk or one of its partitions): each entry of
    its sysfs ``holders`` directory, described (``dm-0 (dm-crypt cryptdata)``, ``md0 (md
    RAID)``)."""
    block = Path(sys_root) / "block"
    disk_dir = block / name
    if not disk_dir.is_dir():  # a partition lives under its disk: /sys/block/sdb/sdb1
        found = [p for p in block.glob(f"*/{name}") if (p / "partition").exists()]
        disk_dir = found[0] if found else disk_dir
    d = disk_dir / "holders"
    if not d.is_dir():
        return []
    return [_describe_holder(h.name, sys_root) for h in sorted(d.iterdir())]


def _describe_holder(holder: str, sys_root: str | Path) -> str:
    """``dm-0 (dm-crypt cryptdata)``: a holder with what it is, from its sysfs entries."""
    base = Path(sys_root) / "block" / holder

    def read(rel: str) -> str:
        try:
            return (base / rel).read_text().strip()
        except OSError:
            return ""

    if holder.startswith("md"):
        level = read("md/level")
        return f"{holder} (md RAID{' ' + level if level else ''})"
    if holder.startswith("dm-") or (base / "dm").is_dir():
        uuid, dm_name = read("dm/uuid"), read("dm/name")
        kind = ("dm-crypt" if uuid.startswith("CRYPT-") else "LVM" if uuid.startswith("LVM-")
                else "device-mapper")
        return f"{holder} ({kind}{' ' + dm_name if dm_name else ''})"
    return holder


def partitions(disk: str, sys_root: str | Path = "/sys") -> list[str]:
    """Partition names of ``disk`` (``sdb1``, ``mmcblk0p2``...)."""
    d = Path(sys_root) / "block" / disk
    return sorted(p.name for p in d.iterdir() if (p / "partition").exists()) if d.is_dir() else []


def system_disks(
    paths: Iterable[str | Path] = SYSTEM_MOUNTS, sys_root: str | Path = "/sys"
) -> set[str]:
    """Disks holding the filesystems of ``paths`` (found by st_dev, so ``/dev/root`` works)."""
    out = set()
    for p in paths:
        try:
            dev = os.stat(p).st_dev
            out.add(disk_of_devnum(os.major(dev), os.minor(dev), sys_root))
        except (OSError, RuntimeError):
            continue  # not present, or on a virtual filesystem with no block device
    return out


def target_problems(
    disk: str,
    *,
    sys_root: str | Path = "/sys",
    proc_mounts: str | Path = "/proc/mounts",
    system_paths: Iterable[str | Path] = SYSTEM_MOUNTS,
    proc_swaps: str | Path = "/proc/swaps",
) -> list[str]:
    """Why writing to ``disk`` is unsafe; empty when it is a removable, unused disk."""
    problems = []
    names = {disk, *partitions(disk, sys_root)}
    for src, where in mounts(proc_mounts):
        if src.startswith("/dev/") and os.path.basename(os.path.realpath(src)) in names:
            kind = "system disk: " if where in SYSTEM_MOUNTS else ""
            problems.append(f"{kind}{os.path.basename(src)} is mounted on {where}")
    for area in swaps(proc_swaps):
        if area.startswith("/dev/") and os.path.basename(os.path.realpath(area)) in names:
            problems.append(f"{os.path.basename(area)} is in use as swap (swapoff it first)")
    for name in sorted(names):
        for holder in holders(name, sys_root):
            problems.append(f"{name} is held by {holder} (close or stop it first)")
    if disk in system_disks(system_paths, sys_root):
        problems.append(f"{disk} holds the running system ({', '.join(map(str, system_paths))})")
    removable = Path(sys_root) / "block" / disk / "removable"
    try:
        if removable.read_text().strip() != "1":
            problems.append(f"{disk} is not removable ({removable} is not 1)")
    except OSError:
        problems.append(f"{disk}: cannot read {removable}")
    return problems


def check_target(
    target: str | Path,
    image: str | Path,
    *,
    force: bool = False,
    allow_file: bool = False,
    sys_root: str | Path = "/sys",
    proc_mounts: str | Path = "/proc/mounts",
    system_paths: Iterable[str | Path] = SYSTEM_MOUNTS,
    proc_swaps: str | Path = "/proc/swaps",
) -> None:
    """Raise ValueError if ``target`` must not be written (see the module docstring)."""
    target = Path(target)
    try:
        st = os.stat(target)
    except FileNotFoundError:
        if allow_file:
            return
        raise FileNotFoundError(f"{target} does not exist") from None
    if stat.S_ISBLK(st.st_mode):
        problems = target_problems(
            disk_of(target, sys_root), sys_root=sys_root, proc_mounts=proc_mounts,
            system_paths=system_paths, proc_swaps=proc_swaps,
        )  # fmt: skip
        if problems and not force:
            raise ValueError(f"refusing {target}: {'; '.join(problems)} (--force to override)")
        return
    if not stat.S_ISREG(st.st_mode) or not allow_file:
        raise ValueError(
            f"refusing {target}: not a block device (use --file-target for a regular file)"
        )
    if os.path.samefile(target, image):
        raise ValueError(f"refusing {target}: it is the image itself")


# Leading bytes of files that are not raw disk images, and what they are.
NOT_AN_IMAGE = {
    b"\x1f\x8b": "gzip-compressed", b"\xfd7zXZ\x00": "xz-compressed",
    b"\x28\xb5\x2f\xfd": "zstd-compressed", b"BZh": "bzip2-compressed",
    b"PK\x03\x04": "a zip archive",
}  # fmt: skip
TAR_MAGIC_AT = 257  # "ustar" in a tar header


def not_an_image(image: str | Path) -> str | None:
    """What ``image`` is when it is a compressed file or an archive, else None."""
    with open(image, "rb") as fh:
        head = fh.read(TAR_MAGIC_AT + 5)
    for magic, what in NOT_AN_IMAGE.items():
        if head.startswith(magic):
            return what
    return "a tar archive" if head[TAR_MAGIC_AT:] == b"ustar" else None


def check_image(image: str | Path, *, require_manifest: bool = True) -> str:
    """The image's sha256, checked against ``IMAGE.manifest.json`` beside it.

    Raises ValueError for a compressed file or an archive, for a missing manifest (unless
    ``require_manifest`` is false) and for a manifest the image does not match.
    """
    image = Path(image)
    if not image.is_file():
        raise FileNotFoundError(f"image {image} not found")
    what = not_an_image(image)
    if what:
        raise ValueError(f"refusing {image}: it is {what}, not a disk image (decompress an "
                         "image first; an overlay tarball is extracted onto a system, not flashed)")
    mpath = manifest_path(image)
    if not mpath.exists() and require_manifest:
        raise ValueError(f"refusing {image}: no manifest {mpath.name} beside it to check it "
                         "against (--no-manifest to flash it unchecked)")
    digest = sha256_file(image)
    if mpath.exists():
        try:
            want = json.loads(mpath.read_text())["image"]["sha256"]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{mpath}: no image.sha256 ({e})") from None
        if want != digest:
            raise ValueError(f"{image}: sha256 {digest} does not match {mpath} ({want})")
    return digest


def _progress(total: int) -> Callable[[int], None]:
    """A progress callback: tqdm if installed, else a single rewritten stderr line."""
    try:
        from tqdm import tqdm
    except ImportError:
        done = [0]

        def line(n: int) -> None:
            done[0] += n
            print(f"\rflash: {done[0] >> 20}/{total >> 20} MiB", end="", file=sys.stderr)
            if done[0] >= total:
                print(file=sys.stderr)

        return line
    bar = tqdm(total=total, unit="B", unit_scale=True, desc="flash", leave=False)

    def update(n: int) -> None:
        bar.update(n)
        if bar.n >= total:
            bar.close()

    return update


def open_target(target: str | Path) -> int:
    """``target`` open for writing: a regular file created or truncated; a block device with
    ``O_EXCL`` (RuntimeError in one line when the kernel reports it busy)."""
    try:
        block = stat.S_ISBLK(os.stat(target).st_mode)
    except FileNotFoundError:
        block = False
    if not block:
        is_file = not Path(target).exists() or Path(target).is_file()
        return os.open(target, os.O_WRONLY | (os.O_CREAT | os.O_TRUNC if is_file else 0), 0o644)
    try:
        return os.open(target, os.O_WRONLY | os.O_EXCL)
    except OSError as exc:
        if exc.errno == errno.EBUSY:
            raise RuntimeError(f"refusing {target}: the kernel reports it busy (EBUSY on an "
                               "exclusive open: mounted, swap, or held by dm-crypt, LVM or md; "
                               "--force cannot override this)") from None
        raise


def write_image(
    image: str | Path, target: str | Path, chunk_size: int, progress: Callable[[int], None]
) -> None:
    """Copy ``image`` to the start of ``target`` in chunks, fsync and drop the cached pages.

    A block device is opened with ``O_EXCL``: the kernel refuses it with ``EBUSY`` while it
    (or a partition of it) is mounted, used as swap or claimed by dm-crypt, LVM or md."""
    fd = open_target(target)
    try:
        with open(image, "rb") as src:
            while block := src.read(chunk_size):
                view = memoryview(block)
                while view:
                    view = view[os.write(fd, view) :]
                progress(len(block))
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)  # read-back must hit the medium
    finally:
        os.close(fd)


def read_back_sha256(target: str | Path, size: int, chunk_size: int) -> str:
    """sha256 of the first ``size`` bytes of ``target``."""
    h = hashlib.sha256()
    with open(target, "rb") as fh:
        left = size
        while left and (block := fh.read(min(chunk_size, left))):
            h.update(block)
            left -= len(block)
    if left:
        raise RuntimeError(f"{target} is {size - left} bytes, shorter than the image ({size})")
    return h.hexdigest()


def flash(
    image: str | Path,
    device: str | Path,
    *,
    force: bool = False,
    allow_file: bool = False,
    chunk_size: int = 4 << 20,
    sys_root: str | Path = "/sys",
    proc_mounts: str | Path = "/proc/mounts",
    system_paths: Iterable[str | Path] = SYSTEM_MOUNTS,
    progress: Callable[[int], None] | None = None,
    require_manifest: bool = True,
    proc_swaps: str | Path = "/proc/swaps",
) -> str:
    """Check, write and verify; returns the verified sha256."""
    if chunk_size <= 0:
        raise ValueError(f"chunk_size={chunk_size} must be > 0")
    digest = check_image(image, require_manifest=require_manifest)
    check_target(
        device, image, force=force, allow_file=allow_file, sys_root=sys_root,
        proc_mounts=proc_mounts, system_paths=system_paths, proc_swaps=proc_swaps,
    )  # fmt: skip
    size = os.path.getsize(image)
    write_image(image, device, chunk_size, progress or _progress(size))
    got = read_back_sha256(device, size, chunk_size)
    if got != digest:
        raise RuntimeError(f"verify failed: {device} reads back {got}, image is {digest}")
    return digest
