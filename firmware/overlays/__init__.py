"""Device-tree overlays for the Pi Zero 2 W: compiled with ``dtc``, checked with ``fdtoverlay``.

The ``.dts`` sources beside this file are written against the upstream
``bcm2837-rpi-zero-2-w.dtb`` that Debian's kernel package ships (Debian's ``raspi-firmware``
ships neither that tree nor overlays for it). The image build compiles them into the boot
partition's ``overlays/``, where ``dtoverlay=NAME`` in ``config.txt`` finds them;
:func:`inspect_merged` reads back what a merged tree says about the USB controller and the
capture bridge.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

SOURCES = Path(__file__).parent
OVERLAYS = ("pinfactory-dwc2", "pinfactory-tc358743")  # the order config.txt applies them in
BRIDGE_COMPATIBLE = "toshiba,tc358743"
UNICAM_COMPATIBLE = "brcm,bcm2835-unicam"


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise RuntimeError(f"{name} not found: apt-get install device-tree-compiler")
    return path


def _run(cmd: list[str]) -> str:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{Path(cmd[0]).name} failed with status {r.returncode}: "
                           f"{r.stderr.strip()}")  # fmt: skip
    return r.stdout


def compile_overlays(out_dir: str | Path, names: tuple[str, ...] = OVERLAYS) -> list[Path]:
    """``dtc -@`` each overlay source into ``out_dir/NAME.dtbo``; returns the files in order."""
    dtc = _tool("dtc")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        src = SOURCES / f"{name}.dts"
        if not src.is_file():
            raise FileNotFoundError(f"overlay {name!r}: no {src}")
        dst = out / f"{name}.dtbo"
        # -@ keeps the overlay's labels, so a merged tree names the nodes it added.
        _run([dtc, "-@", "-q", "-I", "dts", "-O", "dtb", "-o", str(dst), str(src)])
        written.append(dst)
    return written


def merge(base: str | Path, dtbos: list[Path], out: str | Path) -> Path:
    """Apply ``dtbos`` in order to the ``base`` tree with ``fdtoverlay``, as the firmware does."""
    _run([_tool("fdtoverlay"), "-i", str(base), "-o", str(out), *map(str, dtbos)])
    return Path(out)


def _get(dtb: Path, path: str, prop: str, kind: str = "s") -> str | None:
    r = subprocess.run([_tool("fdtget"), "-t", kind, str(dtb), path, prop],
                       capture_output=True, text=True)  # fmt: skip
    return r.stdout.strip() if r.returncode == 0 else None


@dataclass(frozen=True)
class MergedTree:
    """What a merged tree says about the gadget port and the capture path."""

    usb_path: str | None
    usb_dr_mode: str | None
    bridge_path: str | None
    bridge_compatible: str | None
    bridge_bus_status: str | None
    unicam_path: str | None
    unicam_compatible: str | None
    unicam_status: str | None
    linked: bool  # bridge endpoint and unicam endpoint name each other's phandle

    @property
    def ok(self) -> bool:
        """USB peripheral-only, the bridge on an enabled bus, bound to an enabled unicam."""
        return (self.usb_dr_mode == "peripheral" and self.bridge_compatible == BRIDGE_COMPATIBLE
                and self.bridge_bus_status == "okay" and self.unicam_status == "okay"
                and self.unicam_compatible == UNICAM_COMPATIBLE and self.linked)  # fmt: skip


def inspect_merged(dtb: str | Path) -> MergedTree:
    """Read the USB mode and the bridge-to-unicam link out of a merged tree (by its labels)."""
    dtb = Path(dtb)

    def label(name: str) -> str | None:
        return _get(dtb, "/__symbols__", name)

    usb, bridge_ep, unicam_ep = label("usb"), label("tc358743_ep"), label("csi1_ep")
    bridge = bridge_ep.rsplit("/port/", 1)[0] if bridge_ep else None
    unicam = unicam_ep.rsplit("/port/", 1)[0] if unicam_ep else None
    linked = bool(bridge_ep and unicam_ep) and (
        _get(dtb, bridge_ep, "remote-endpoint", "u") == _get(dtb, unicam_ep, "phandle", "u")
        and _get(dtb, unicam_ep, "remote-endpoint", "u") == _get(dtb, bridge_ep, "phandle", "u")
    )
    return MergedTree(
        usb_path=usb,
        usb_dr_mode=_get(dtb, usb, "dr_mode") if usb else None,
        bridge_path=bridge,
        bridge_compatible=_get(dtb, bridge, "compatible") if bridge else None,
        bridge_bus_status=_get(dtb, bridge.rsplit("/", 1)[0], "status") if bridge else None,
        unicam_path=unicam,
        unicam_compatible=_get(dtb, unicam, "compatible") if unicam else None,
        unicam_status=_get(dtb, unicam, "status") if unicam else None,
        linked=linked,
    )
