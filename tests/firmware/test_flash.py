"""Flashing to a file-backed target, and the refusals on fake /proc/mounts and /sys trees."""

import json
import os

import pytest

from firmware import flash
from firmware.image import manifest_path, sha256_file

MiB = 1 << 20


def write_image(path, data):
    """An image and the manifest beside it, as ``firmware build`` leaves them."""
    path.write_bytes(data)
    manifest_path(path).write_text(json.dumps({"image": {"sha256": sha256_file(path)}}))
    return path


@pytest.fixture
def image(tmp_path):
    # An MBR's boot code area is zero here, as in a built image; random bytes follow.
    return write_image(tmp_path / "pf.img", bytes(512) + os.urandom(MiB) + bytes(MiB // 2 - 389))


def fake_sys(root, disk, parts=(), removable="1", devnum="8:16"):
    d = root / "block" / disk
    d.mkdir(parents=True)
    (d / "removable").write_text(removable + "\n")
    for p in parts:
        (d / p).mkdir()
        (d / p / "partition").write_text("1\n")
    (root / "dev/block").mkdir(parents=True, exist_ok=True)
    os.symlink(d, root / "dev/block" / devnum)
    return root


def test_flash_to_file_target_writes_and_verifies(tmp_path, image):
    target = tmp_path / "card.bin"
    seen = []
    digest = flash.flash(
        image, target, allow_file=True, chunk_size=256 * 1024, progress=seen.append
    )
    assert digest == sha256_file(image) and target.read_bytes() == image.read_bytes()
    assert sum(seen) == image.stat().st_size and len(seen) == 7


def test_existing_larger_file_target_is_truncated_to_the_image(tmp_path, image):
    target = tmp_path / "card.bin"
    target.write_bytes(b"x" * (3 * MiB))
    flash.flash(image, target, allow_file=True, progress=lambda n: None)
    assert target.read_bytes() == image.read_bytes()


def test_regular_file_needs_file_target(tmp_path, image):
    target = tmp_path / "card.bin"
    target.write_bytes(b"keep")
    with pytest.raises(ValueError, match="not a block device.*--file-target"):
        flash.flash(image, target, progress=lambda n: None)
    assert target.read_bytes() == b"keep"
    with pytest.raises(ValueError, match="the image itself"):
        flash.flash(image, image, allow_file=True)
    with pytest.raises(ValueError, match="not a block device"):
        flash.flash(image, tmp_path, allow_file=True)


def test_manifest_mismatch_is_refused(tmp_path, image):
    mpath = manifest_path(image)
    assert mpath.name == "pf.img.manifest.json"
    mpath.write_text(json.dumps({"image": {"sha256": "0" * 64}}))
    target = tmp_path / "card.bin"
    with pytest.raises(ValueError, match="does not match"):
        flash.flash(image, target, allow_file=True)
    assert not target.exists()
    mpath.write_text(json.dumps({"image": {"sha256": sha256_file(image)}}))
    flash.flash(image, target, allow_file=True, progress=lambda n: None)


def test_an_image_without_a_manifest_needs_no_manifest(tmp_path, image):
    manifest_path(image).unlink()
    target = tmp_path / "card.bin"
    with pytest.raises(ValueError, match=r"no manifest pf.img.manifest.json .*--no-manifest"):
        flash.flash(image, target, allow_file=True, progress=lambda n: None)
    assert not target.exists()
    digest = flash.flash(image, target, allow_file=True, progress=lambda n: None,
                         require_manifest=False)
    assert digest == sha256_file(image) and target.read_bytes() == image.read_bytes()


def test_a_manifest_without_the_image_hash_is_refused(tmp_path, image):
    manifest_path(image).write_text(json.dumps({"image": {"size": 1}}))
    with pytest.raises(ValueError, match="no image.sha256"):
        flash.flash(image, tmp_path / "card.bin", allow_file=True, require_manifest=False)


def test_the_overlay_tarball_and_compressed_images_are_not_images(tmp_path):
    import gzip
    import lzma
    import tarfile

    from firmware.image import write_overlay_tarball

    overlay = write_overlay_tarball(tmp_path / "overlay.tar.gz")
    with gzip.open(overlay) as gz:
        plain_tar = tmp_path / "overlay.tar"
        plain_tar.write_bytes(gz.read())
    assert tarfile.is_tarfile(plain_tar)
    xz = tmp_path / "pf.img.xz"
    xz.write_bytes(lzma.compress(bytes(4096)))
    target = tmp_path / "card.bin"
    for path, what in ((overlay, "gzip-compressed"), (plain_tar, "a tar archive"),
                       (xz, "xz-compressed")):
        write_image(path, path.read_bytes())  # a matching manifest does not make it an image
        for require in (True, False):
            with pytest.raises(ValueError, match=f"it is {what}, not a disk image"):
                flash.flash(path, target, allow_file=True, require_manifest=require)
    assert not target.exists()


def test_missing_image(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        flash.flash(tmp_path / "none.img", tmp_path / "t", allow_file=True)


def test_mounted_partition_is_refused(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "sdx", parts=["sdx1", "sdx2"])
    mounts = tmp_path / "mounts"
    mounts.write_text("/dev/sda1 / ext4 rw 0 0\n/dev/sdx2 /media/my\\040card vfat rw 0 0\n")
    problems = flash.target_problems("sdx", sys_root=sys_root, proc_mounts=mounts, system_paths=())
    assert problems == ["sdx2 is mounted on /media/my card"]
    mounts.write_text("/dev/sda1 / ext4 rw 0 0\n")
    assert (
        flash.target_problems("sdx", sys_root=sys_root, proc_mounts=mounts, system_paths=()) == []
    )


def test_system_disk_by_mount_and_by_st_dev(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "sdy", parts=["sdy1", "sdy2"])
    dev = os.stat(tmp_path).st_dev
    os.unlink(sys_root / "dev/block/8:16")
    os.symlink(sys_root / "block/sdy/sdy2", sys_root / f"dev/block/{os.major(dev)}:{os.minor(dev)}")
    assert flash.system_disks([tmp_path], sys_root) == {"sdy"}
    mounts = tmp_path / "mounts"
    mounts.write_text("/dev/sdy1 /boot/firmware vfat rw 0 0\n")
    problems = flash.target_problems(
        "sdy", sys_root=sys_root, proc_mounts=mounts, system_paths=[tmp_path]
    )
    assert problems[0] == "system disk: sdy1 is mounted on /boot/firmware"
    assert problems[1].startswith("sdy holds the running system")


def test_non_removable_disk_is_refused(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "nvme0n1", removable="0")
    mounts = tmp_path / "mounts"
    mounts.write_text("")
    (problem,) = flash.target_problems(
        "nvme0n1", sys_root=sys_root, proc_mounts=mounts, system_paths=()
    )
    assert "not removable" in problem


def test_disk_of_devnum_maps_partitions_to_their_disk(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "mmcblk0", parts=["mmcblk0p1"], devnum="179:0")
    os.symlink(sys_root / "block/mmcblk0/mmcblk0p1", sys_root / "dev/block/179:1")
    assert flash.disk_of_devnum(179, 0, sys_root) == "mmcblk0"
    assert flash.disk_of_devnum(179, 1, sys_root) == "mmcblk0"
    assert flash.partitions("mmcblk0", sys_root) == ["mmcblk0p1"]
    with pytest.raises(RuntimeError, match="179:9"):
        flash.disk_of_devnum(179, 9, sys_root)


@pytest.mark.skipif(os.geteuid() != 0, reason="creating a block device node needs root")
def test_block_device_node_is_checked_unless_forced(tmp_path, image):
    sys_root = fake_sys(tmp_path / "sys", "sdz", parts=["sdz1"], devnum="7:200")
    node = tmp_path / "sdz"
    os.mknod(node, 0o600 | 0o060000, os.makedev(7, 200))  # S_IFBLK; never opened
    mounts = tmp_path / "mounts"
    mounts.write_text("/dev/sdz1 /mnt vfat rw 0 0\n")
    kw = dict(sys_root=sys_root, proc_mounts=mounts, system_paths=())
    with pytest.raises(ValueError, match=r"sdz1 is mounted on /mnt \(--force to override\)"):
        flash.check_target(node, image, **kw)
    flash.check_target(node, image, force=True, **kw)


# --- holders, swap and O_EXCL (issue 27, finding 6: swap, dm-crypt, LVM and md passed) -----


def _holder(sys_root, under, holder, uuid="", dm_name="", level=""):
    """``holder`` in ``under``'s sysfs holders directory, and its own /sys/block entry."""
    (sys_root / under / "holders").mkdir(parents=True, exist_ok=True)
    (sys_root / under / "holders" / holder).mkdir()
    base = sys_root / "block" / holder
    if holder.startswith("dm-"):
        (base / "dm").mkdir(parents=True)
        (base / "dm/uuid").write_text(uuid + "\n")
        (base / "dm/name").write_text(dm_name + "\n")
    elif level:
        (base / "md").mkdir(parents=True)
        (base / "md/level").write_text(level + "\n")


@pytest.mark.parametrize("holder, uuid, dm_name, level, described", [
    ("dm-0", "CRYPT-LUKS2-0123-cryptcard", "cryptcard", "", "dm-0 (dm-crypt cryptcard)"),
    ("dm-1", "LVM-abcdef", "vg0-home", "", "dm-1 (LVM vg0-home)"),
    ("md0", "", "", "raid1", "md0 (md RAID raid1)"),
])
def test_a_partition_with_a_holder_is_refused(tmp_path, holder, uuid, dm_name, level, described):
    sys_root = fake_sys(tmp_path / "sys", "sdx", parts=["sdx1", "sdx2"])
    empty = tmp_path / "empty"
    empty.write_text("")
    kw = dict(sys_root=sys_root, proc_mounts=empty, proc_swaps=empty, system_paths=())
    assert flash.target_problems("sdx", **kw) == []
    _holder(sys_root, "block/sdx/sdx2", holder, uuid, dm_name, level)
    assert flash.target_problems("sdx", **kw) == [
        f"sdx2 is held by {described} (close or stop it first)"]


def test_a_disk_with_a_holder_is_refused(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "sdx")
    _holder(sys_root, "block/sdx", "dm-3", "LVM-xyz", "vg1-data")
    empty = tmp_path / "empty"
    empty.write_text("")
    (problem,) = flash.target_problems("sdx", sys_root=sys_root, proc_mounts=empty,
                                       proc_swaps=empty, system_paths=())
    assert problem == "sdx is held by dm-3 (LVM vg1-data) (close or stop it first)"


def test_a_swap_partition_is_refused(tmp_path):
    sys_root = fake_sys(tmp_path / "sys", "sdx", parts=["sdx1", "sdx2"])
    empty, swaps = tmp_path / "empty", tmp_path / "swaps"
    empty.write_text("")
    swaps.write_text("Filename\t\t\t\tType\t\tSize\t\tUsed\t\tPriority\n"
                     "/dev/sdx1                               partition\t1048572\t\t0\t\t-2\n"
                     "/swapfile                               file\t\t1048572\t\t0\t\t-3\n")
    assert flash.target_problems("sdx", sys_root=sys_root, proc_mounts=empty, proc_swaps=swaps,
                                 system_paths=()) == [
        "sdx1 is in use as swap (swapoff it first)"]


def test_a_holder_refuses_the_block_device_node_unless_forced(tmp_path, image):
    if os.geteuid() != 0:
        pytest.skip("creating a block device node needs root")
    sys_root = fake_sys(tmp_path / "sys", "sdz", parts=["sdz1"], devnum="7:200")
    _holder(sys_root, "block/sdz/sdz1", "dm-0", "CRYPT-LUKS2-x", "card")
    node = tmp_path / "sdz"
    os.mknod(node, 0o600 | 0o060000, os.makedev(7, 200))  # S_IFBLK; never opened
    empty = tmp_path / "empty"
    empty.write_text("")
    with pytest.raises(ValueError, match=r"sdz1 is held by dm-0 \(dm-crypt card\)"):
        flash.check_target(node, image, sys_root=sys_root, proc_mounts=empty, proc_swaps=empty,
                           system_paths=())


@pytest.fixture
def loop_device(tmp_path):
    """A real loop block device over a 2 MiB file (root and losetup needed)."""
    import shutil
    import subprocess

    if os.geteuid() != 0 or not shutil.which("losetup"):
        pytest.skip("a loop device needs root and losetup")
    backing = tmp_path / "card.backing"
    backing.write_bytes(bytes(2 * MiB))
    made = subprocess.run(["losetup", "--find", "--show", str(backing)], capture_output=True,
                          text=True)
    if made.returncode != 0:
        pytest.skip(f"losetup: {made.stderr.strip()}")
    dev = made.stdout.strip()
    try:
        yield dev
    finally:
        subprocess.run(["losetup", "--detach", dev], check=False)


def test_the_kernel_s_exclusive_open_refuses_a_claimed_device(tmp_path, image, loop_device):
    # another claim on the device (as a mount, dm-crypt, LVM or md makes): O_EXCL gets EBUSY
    claim = os.open(loop_device, os.O_RDONLY | os.O_EXCL)
    try:
        with pytest.raises(RuntimeError, match=r"the kernel reports it busy \(EBUSY"):
            flash.flash(image, loop_device, force=True, progress=lambda n: None)
    finally:
        os.close(claim)
    # and once the claim is gone the same device is written and verified
    digest = flash.flash(image, loop_device, force=True, progress=lambda n: None)
    assert digest == sha256_file(image)
