"""Build the edge image (or take one) and boot it under qemu-system-aarch64 until ready.

The kernel and initrd are read out of the image's FAT partition with mtools (no loop mount)
and booted on ``-M virt -cpu cortex-a53`` with the image as a virtio disk (``-snapshot``, so
the image is not changed). A ``pinfactory-firstboot.toml`` is put on a copy of the image's boot
partition first, so the first-boot service runs too. ``dummy_hcd`` is loaded from the kernel
command line to give the gadget service a UDC, as dwc2 does on the Pi. The boot counts as
ready when the serial console shows ``--marker`` (default: systemd starting the device
runtime, which it reports only after the runtime's READY=1). Build and boot durations and
the pinfactory lines seen on the console go to ``bench/results/image_check.json``.

    .venv/bin/python -m bench.image_check [--image build/pinfactory.img] [--timeout 900]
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

MARKER = r"Started pinfactory-device"  # the unit reached READY=1 (Type=notify)
FIRSTBOOT = 'hostname = "pf-qemu"\ndevice_key = "' + "ab" * 32 + '"\n'
WATCH = re.compile(r"pinfactory|pf-qemu|multi-user|Kernel panic|login:", re.IGNORECASE)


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
                       "modules-load=dummy_hcd panic=-1",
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
        "console": seen[-60:],
        "qemu": " ".join(cmd[:6]),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image", help="existing image (default: build one into build/)")
    p.add_argument("--timeout", type=float, default=900.0, help="boot timeout in seconds")
    p.add_argument("--marker", default=MARKER, help="console regex that means ready")
    args = p.parse_args()
    if shutil.which("qemu-system-aarch64") is None:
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
    result.update(boot(image, args.timeout, args.marker))
    print(write_result("image_check", result))
    return 0 if result["ready"] else 1


if __name__ == "__main__":
    sys.exit(main())
