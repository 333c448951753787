"""Build the edge image (or take one) and boot it under qemu-system-aarch64 until ready.

The kernel and initrd are read out of the image's FAT partition with mtools (no loop mount)
and booted on ``-M virt -cpu cortex-a53`` with the image as a virtio disk (``-snapshot``, so
the image is not changed). A ``pinfactory-firstboot.toml`` is put on a copy of the image's boot
partition first, so the first-boot service runs too. ``dummy_hcd`` is loaded from the kernel
command line to give the gadget service a UDC, as dwc2 does on the Pi. The boot counts as
ready when the serial console shows ``--marker`` (default: systemd starting the device
runtime, which it reports only after the runtime's READY=1). Build and boot durations and
the pinfactory lines seen on the console go to ``bench/results/image_check.json``.

Before booting, the check reads the image itself: the Zero 2 W device tree and the compiled
overlays out of the FAT partition, merged with ``fdtoverlay`` in the order ``config.txt``
names them (USB mode and the bridge-to-unicam link read back from the merged tree); and, with
``debugfs`` on the root partition, the kernel modules the gadget and capture need and the
linuxpy package, beside the imports the build ran in the rootfs.

    .venv/bin/python -m bench.image_check [--image build/pinfactory.img] [--timeout 900]
                                          [--no-boot]
"""

from __future__ import annotations

import argparse
import json
import re
import selectors
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from firmware.image import ZERO_2_W_DTB
from firmware.overlays import inspect_merged, merge

MARKER = r"Started pinfactory-device"  # the unit reached READY=1 (Type=notify)
FIRSTBOOT = 'hostname = "pf-qemu"\ndevice_key = "' + "ab" * 32 + '"\n'
WATCH = re.compile(r"pinfactory|pf-qemu|multi-user|Kernel panic|login:|modules-load|"
                   r"insert module|taint|unicam|tc358743", re.IGNORECASE)
# Loaded at boot in qemu as well as dummy_hcd: the capture drivers load against this kernel
# (symbol versions, dependencies), though the virt machine has no device for them to bind.
BOOT_MODULES = ("dummy_hcd", "tc358743", "bcm2835_unicam")
MODULE_FAILURE = re.compile(r"Failed to (insert module|start .*modules-load)", re.IGNORECASE)


def boot_files(image: Path, manifest: dict, out: Path) -> tuple[Path, Path, str]:
    """Copy kernel and initrd out of the boot partition; returns them and the root PARTUUID."""
    boot = manifest["partitions"][0]
    spec = f"{image}@@{boot['start_sector'] * 512}"
    names = subprocess.run(["mdir", "-b", "-i", spec, "::"], capture_output=True, text=True,
                           check=True).stdout.split()  # fmt: skip
    kernel = next(n.removeprefix("::/") for n in names if "vmlinuz-" in n)
    initrd = next(n.removeprefix("::/") for n in names if "initrd.img-" in n)
    for n in (kernel, initrd):
        subprocess.run(["mcopy", "-n", "-i", spec, f"::{n}", str(out / n)], check=True)
    return out / kernel, out / initrd, manifest["partitions"][1]["partuuid"]


def _fat(image: Path, manifest: dict) -> str:
    return f"{image}@@{manifest['partitions'][0]['start_sector'] * 512}"


def _root(image: Path, manifest: dict) -> str:
    return f"{image}?offset={manifest['partitions'][1]['start_sector'] * 512}"


def _in_root(image: Path, manifest: dict, path: str) -> bool:
    r = subprocess.run(["debugfs", "-R", f"stat {path}", _root(image, manifest)],
                       capture_output=True, text=True)  # fmt: skip
    return r.returncode == 0 and "Inode:" in r.stdout


def device_tree(image: Path, manifest: dict) -> dict:
    """Merge the image's overlays into its Zero 2 W tree as config.txt orders them; read back."""
    fat = _fat(image, manifest)
    config = subprocess.run(["mtype", "-i", fat, "::config.txt"], capture_output=True,
                            text=True, check=True).stdout  # fmt: skip
    names = [ln.split("=", 1)[1].split(",")[0] for ln in config.splitlines()
             if ln.startswith("dtoverlay=")]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        subprocess.run(["mcopy", "-n", "-i", fat, f"::{ZERO_2_W_DTB}", str(work / "base.dtb")],
                       check=True)  # fmt: skip
        dtbos = []
        for n in names:
            dst = work / f"{n}.dtbo"
            subprocess.run(["mcopy", "-n", "-i", fat, f"::overlays/{n}.dtbo", str(dst)],
                           check=True)  # fmt: skip
            dtbos.append(dst)
        merged = merge(work / "base.dtb", dtbos, work / "merged.dtb")
        tree = inspect_merged(merged)
        dts = subprocess.run(["dtc", "-q", "-I", "dtb", "-O", "dts", str(merged)],
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
    return {"base": ZERO_2_W_DTB, "overlays": names, "ok": tree.ok, **vars(tree),
            "dts_excerpt": dts_excerpt(dts, ("usb@7e980000", "tc358743@f", "csi@7e801000"))}


def dts_excerpt(dts: str, nodes: tuple[str, ...]) -> list[str]:
    """The lines of each named node (to its closing brace) in ``dtc -O dts`` output."""
    lines, out = dts.splitlines(), []
    for i, ln in enumerate(lines):
        if ln.strip().split(" ")[0] in nodes and ln.rstrip().endswith("{"):
            depth = 0
            for node_line in lines[i:]:
                out.append(node_line.replace("\t", "  "))
                depth += node_line.count("{") - node_line.count("}")
                if depth == 0:
                    break
    return out


def kernel_and_python(image: Path, manifest: dict) -> dict:
    """The build's module and import findings, each module and linuxpy looked up in the image."""
    kernel = manifest.get("kernel") or {}
    version, modules = kernel.get("version"), kernel.get("modules") or {}
    in_image = {
        name: rel is not None and _in_root(image, manifest, f"/usr/lib/modules/{version}/{rel}")
        for name, rel in modules.items()
    }
    py = next((k.removeprefix("wheel/linuxpy-").split("-")[0] for k in manifest["files"]
               if k.startswith("wheel/linuxpy-")), None)  # fmt: skip
    site = manifest.get("python_site")
    return {
        "kernel": version,
        "kernel_package": next((f"{k} {v}" for k, v in manifest["packages"].items()
                                if k.startswith("linux-image-") and k[12:13].isdigit()), None),
        "modules": {n: (modules[n] if in_image[n] else None) for n in modules},
        "modules_missing": sorted(n for n, ok in in_image.items() if not ok),
        "modules_built_from_source": kernel.get("built_from_source"),
        "linuxpy_wheel": py,
        "linuxpy_in_image": bool(site)
        and _in_root(image, manifest, f"{site}/linuxpy/__init__.py"),
        "imports_in_rootfs": manifest.get("imports"),
    }


def boot(image: Path, timeout: float, marker: str) -> dict:
    """Boot ``image`` and wait for ``marker`` on the console."""
    manifest = json.loads(image.with_name(image.name + ".manifest.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        disk = work / "disk.img"
        subprocess.run(["cp", "--sparse=always", str(image), str(disk)], check=True)
        (work / "pinfactory-firstboot.toml").write_text(FIRSTBOOT)
        offset = manifest["partitions"][0]["start_sector"] * 512
        subprocess.run(["mcopy", "-i", f"{disk}@@{offset}",
                        str(work / "pinfactory-firstboot.toml"), "::"], check=True)  # fmt: skip
        kernel, initrd, partuuid = boot_files(disk, manifest, work)
        cmd = [
            "qemu-system-aarch64", "-M", "virt", "-cpu", "cortex-a53", "-smp", "2", "-m", "1024",
            "-nographic", "-no-reboot", "-nic", "none", "-kernel", str(kernel),
            "-initrd", str(initrd),
            "-append", f"console=ttyAMA0 root=PARTUUID={partuuid} rw rootwait "
                       f"modules-load={','.join(BOOT_MODULES)} panic=-1",
            "-drive", f"file={disk},format=raw,if=virtio",
        ]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)  # fmt: skip
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        seen: list[str] = []
        buf, ready_s, pattern = b"", None, re.compile(marker)
        try:
            while ready_s is None and time.monotonic() - t0 < timeout and proc.poll() is None:
                if not sel.select(timeout=1.0):
                    continue
                chunk = proc.stdout.read1(4096)  # type: ignore[attr-defined]
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for raw in lines:
                    line = re.sub(r"\x1b\[[0-9;]*m", "", raw.decode(errors="replace")).strip()
                    if WATCH.search(line):
                        seen.append(f"{time.monotonic() - t0:7.1f}s {line}")
                        print(seen[-1], file=sys.stderr)
                    if pattern.search(line):
                        ready_s = time.monotonic() - t0
                # A prompt such as "login:" ends without a newline: look at the partial line too.
                if ready_s is None and pattern.search(buf.decode(errors="replace")):
                    ready_s = time.monotonic() - t0
        finally:
            proc.kill()
            proc.wait()
    return {
        "ready": ready_s is not None,
        "boot_to_ready_s": None if ready_s is None else round(ready_s, 1),
        "waited_s": round(time.monotonic() - t0, 1),
        "marker": marker,
        "boot_modules": list(BOOT_MODULES),
        "boot_modules_failed": [ln for ln in seen if MODULE_FAILURE.search(ln)],
        "console": seen[-60:],
        "qemu": " ".join(cmd[:6]),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image", help="existing image (default: build one into build/)")
    p.add_argument("--timeout", type=float, default=900.0, help="boot timeout in seconds")
    p.add_argument("--marker", default=MARKER, help="console regex that means ready")
    p.add_argument("--no-boot", action="store_true", help="check the image's files only")
    args = p.parse_args()
    if shutil.which("qemu-system-aarch64") is None and not args.no_boot:
        print("qemu-system-aarch64 missing: apt-get install qemu-system-arm", file=sys.stderr)
        return 2
    result: dict = {}
    if args.image:
        image = Path(args.image)
    else:
        from firmware.image import build_image

        t0 = time.monotonic()
        image = build_image("build/pinfactory.img")
        result["build_s"] = round(time.monotonic() - t0, 1)
    manifest = json.loads(image.with_name(image.name + ".manifest.json").read_text())
    result["build_timings_s"] = manifest.get("timings_s")
    result["image_bytes"] = manifest["image"]["size"]
    result["device_tree"] = device_tree(image, manifest)
    result.update(kernel_and_python(image, manifest))
    imports = result["imports_in_rootfs"] or {}
    files_ok = (result["device_tree"]["ok"] and not result["modules_missing"]
                and result["linuxpy_in_image"] and imports
                and all(v == "ok" for v in imports.values()))  # fmt: skip
    if not args.no_boot:
        result.update(boot(image, args.timeout, args.marker))
    print(write_result("image_check", result))
    booted = result.get("ready", True) and not result.get("boot_modules_failed")
    return 0 if files_ok and booted else 1


if __name__ == "__main__":
    sys.exit(main())
