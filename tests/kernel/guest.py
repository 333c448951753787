"""A real Linux kernel for the device's kernel-facing code: Debian's kernel booted under QEMU.

This machine's own kernel has no V4L2, no USB gadget stack and no loadable modules, so the
kernel tests boot Debian's distribution kernel (``linux-image-amd64``) under ``qemu-system-x86``
with TCG, on an initramfs of busybox and the modules the tests need: ``vivid`` (V4L2 with an
HDMI input: EDID, DV timings, signal controls, source-change events), ``dummy_hcd`` (a UDC
whose host side is the same kernel), ``libcomposite`` with ``f_hid`` and ``f_ncm``, and the
host-side drivers ``usbhid``, ``hid-generic``, ``evdev`` and ``cdc_ncm``.

The guest mounts this machine's root read-only over virtio-9p and ``chroot``s into it, so the
checkout and its ``.venv`` run unchanged wherever they are (/tmp included: the guest's
writable scratch space is a tmpfs on /run, ``TMPDIR=/run/tmp``, never one over /tmp); a
second 9p share, writable, is the guest's output folder, which holds the script the guest
runs and what it writes back. Everything the guest
needs comes from apt packages that ``scripts/setup.sh`` installs.

Run a command in a guest by hand::

    .venv/bin/python -m tests.kernel.guest -- .venv/bin/python -c 'import os; print(os.uname())'
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

#: Modules loaded in the guest, with their parameters; dependencies are resolved by modprobe.
#: vivid: one instance whose one capture input is HDMI (input_types 2 bits per input, 3 =
#: HDMI; drivers/media/test-drivers/vivid/vivid-core.c), no other node types than video
#: capture (node_types bit 0), so /dev/video0 is the HDMI capture node.
GUEST_MODULES: tuple[tuple[str, str], ...] = (
    ("virtio_pci", ""),
    ("9pnet_virtio", ""),
    ("9p", ""),
    ("vivid", "n_devs=1 node_types=0x1 num_inputs=1 input_types=0x3 num_outputs=0"),
    ("dummy_hcd", ""),
    ("libcomposite", ""),
    ("usb_f_hid", ""),
    ("usb_f_ncm", ""),
    ("usbhid", ""),
    ("hid_generic", ""),
    ("evdev", ""),
    ("cdc_ncm", ""),
    ("veth", ""),
)
APT_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "v4l-utils")
BUSYBOX = "/bin/busybox"

INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
while read -r ko params; do
    insmod "/modules/$ko" $params || echo "guest: insmod $ko failed"
done < /modules/order
mkdir -p /root /out
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=loose,ro hostroot /root
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 out /out
R=/root
mount -t proc proc $R/proc
mount -t sysfs sys $R/sys
mount -t configfs none $R/sys/kernel/config
mount -t devtmpfs dev $R/dev
mkdir -p $R/dev/pts; mount -t devpts devpts $R/dev/pts
mount -t tmpfs run $R/run
mkdir -p $R/run/tmp $R/run/home
OUT=$(cat /out/.path)
mkdir -p "$R$OUT"
mount --bind /out "$R$OUT"
ip link set lo up
echo "guest: ready after $(cut -d' ' -f1 /proc/uptime) s"
SCRATCH="TMPDIR=/run/tmp HOME=/run/home"
chroot $R /bin/sh -c "cd $(cat /out/.cwd) && $SCRATCH exec /bin/sh $OUT/run.sh" \
    > /out/stdout 2> /out/stderr
echo $? > /out/rc
sync
echo "guest: done"
reboot -f
"""


class GuestUnavailable(RuntimeError):
    """This machine cannot boot the test guest: the one-line reason."""


@dataclass
class GuestResult:
    """What a guest run gave back: the command's exit status, its output, the console."""

    rc: int
    stdout: str
    stderr: str
    console: str
    wall_s: float
    out_dir: Path


def newest_kernel() -> tuple[Path, str]:
    """The newest /boot/vmlinuz-VERSION that has its modules in /lib/modules/VERSION."""
    found = []
    for image in glob.glob("/boot/vmlinuz-*"):
        version = image.removeprefix("/boot/vmlinuz-")
        if os.path.isdir(f"/lib/modules/{version}"):
            found.append((version, Path(image)))
    if not found:
        raise GuestUnavailable("kernel tests need Debian's kernel: apt-get install "
                               f"{' '.join(APT_PACKAGES)} (no /boot/vmlinuz-* with modules)")
    version, image = max(found, key=lambda f: [int(p) if p.isdigit() else 0
                                               for p in re.split(r"[.-]", f[0])])
    return image, version


def check_tools() -> None:
    """Raise GuestUnavailable naming what is missing."""
    missing = [tool for tool in ("qemu-system-x86_64", "modprobe") if shutil.which(tool) is None]
    if not os.path.exists(BUSYBOX):
        missing.append(BUSYBOX)
    if missing:
        raise GuestUnavailable(f"kernel tests need {', '.join(missing)}: apt-get install "
                               f"{' '.join(APT_PACKAGES)}")


def module_files(version: str, modules: Sequence[tuple[str, str]]) -> list[tuple[Path, str]]:
    """Every module file to insmod, dependencies first, each once, with its parameters."""
    order: list[tuple[Path, str]] = []
    seen: set[Path] = set()
    for name, params in modules:
        shown = subprocess.run(["modprobe", "-S", version, "--show-depends", name],
                               capture_output=True, text=True)
        if shown.returncode != 0:
            raise GuestUnavailable(f"kernel {version} has no module {name}: "
                                   f"{shown.stderr.strip()}")
        lines = [line.split() for line in shown.stdout.splitlines()
                 if line.startswith("insmod ")]
        for i, parts in enumerate(lines):
            path = Path(parts[1])
            if path in seen:
                continue
            seen.add(path)
            order.append((path, params if i == len(lines) - 1 else ""))
    return order


def _cpio_entry(name: str, mode: int, data: bytes = b"") -> bytes:
    """One entry of a "newc" cpio archive, the format the kernel unpacks as an initramfs."""
    encoded = name.encode() + b"\0"
    header = b"070701" + b"".join(f"{v:08x}".encode() for v in (
        0, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(encoded), 0))
    pad = lambda n: b"\0" * (-n % 4)  # noqa: E731
    return header + encoded + pad(len(header) + len(encoded)) + data + pad(len(data))


def build_initramfs(version: str, path: Path,
                    modules: Sequence[tuple[str, str]] = GUEST_MODULES) -> Path:
    """Write the guest's initramfs to `path`: busybox, the modules (decompressed), init."""
    entries = [_cpio_entry(d, 0o40755) for d in ("bin", "proc", "sys", "dev", "modules")]
    entries.append(_cpio_entry("bin/busybox", 0o100755, Path(BUSYBOX).read_bytes()))
    entries.append(_cpio_entry("init", 0o100755, INIT.encode()))
    order = []
    for ko, params in module_files(version, modules):
        data = ko.read_bytes()
        name = ko.name
        if name.endswith(".xz"):
            import lzma

            data, name = lzma.decompress(data), name.removesuffix(".xz")
        elif name.endswith(".zst"):
            data = subprocess.run(["zstd", "-dc", str(ko)], capture_output=True,
                                  check=True).stdout
            name = name.removesuffix(".zst")
        entries.append(_cpio_entry(f"modules/{name}", 0o100644, data))
        order.append(f"{name} {params}".rstrip())
    entries.append(_cpio_entry("modules/order", 0o100644, ("\n".join(order) + "\n").encode()))
    entries.append(_cpio_entry("TRAILER!!!", 0))
    path.write_bytes(b"".join(entries))
    return path


def run_in_guest(script: str, *, cwd: str | os.PathLike[str] | None = None,
                 timeout_s: float = 600.0, memory_mb: int = 2048, cpus: int = 2,
                 out_dir: Path | None = None) -> GuestResult:
    """Boot the guest, run the shell `script` in it (chrooted into this machine's root, in
    `cwd`, default this process's), and return its result; `out_dir` (a new temporary folder
    when None) is the writable folder the guest sees at the same path."""
    check_tools()
    image, version = newest_kernel()
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="pf-guest-"))
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    for leftover in ("rc", "stdout", "stderr"):
        (out / leftover).unlink(missing_ok=True)
    (out / ".path").write_text(str(out))
    (out / ".cwd").write_text(str(Path(cwd or os.getcwd()).resolve()))
    (out / "run.sh").write_text(script)
    initrd = build_initramfs(version, out / ".initramfs.cpio")
    argv = ["qemu-system-x86_64", "-accel", "tcg", "-cpu", "max", "-smp", str(cpus),
            "-m", str(memory_mb), "-nographic", "-no-reboot", "-nic", "none",
            "-kernel", str(image), "-initrd", str(initrd),
            "-append", "console=ttyS0 panic=-1 loglevel=4 rdinit=/init",
            "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,"
                       "multidevs=remap",
            "-virtfs", f"local,path={out},mount_tag=out,security_model=none"]
    start = time.monotonic()
    try:
        done = subprocess.run(argv, stdin=subprocess.DEVNULL, capture_output=True,
                              timeout=timeout_s)
        console = done.stdout.decode(errors="replace") + done.stderr.decode(errors="replace")
    except subprocess.TimeoutExpired as exc:
        console = (exc.stdout or b"").decode(errors="replace")
        raise GuestUnavailable(f"the guest did not finish within {timeout_s:.0f} s; console "
                               f"tail: {console[-2000:]}") from None
    wall = time.monotonic() - start
    rc_file = out / "rc"
    if not rc_file.exists():
        raise GuestUnavailable(f"the guest ended without running the script; console tail: "
                               f"{console[-3000:]}")
    read = lambda name: (out / name).read_text(errors="replace")  # noqa: E731
    return GuestResult(int(read("rc").strip() or "1"), read("stdout"), read("stderr"),
                       console, wall, out)


def main(argv: list[str] | None = None) -> int:
    """Run a command in the guest and print its output (a debugging aid)."""
    parser = argparse.ArgumentParser(prog="python -m tests.kernel.guest",
                                     description="run a command in the kernel-test guest")
    parser.add_argument("--timeout", type=float, default=600.0)
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    command = [c for c in args.command if c != "--"] or ["uname", "-a"]
    try:
        result = run_in_guest(shlex.join(command) + "\n", timeout_s=args.timeout)
    except GuestUnavailable as exc:
        print(f"guest: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(result.stdout)
    sys.stderr.write(result.stderr)
    print(f"guest: rc {result.rc}, {result.wall_s:.1f} s", file=sys.stderr)
    return result.rc


if __name__ == "__main__":
    sys.exit(main())
