"""Composite USB gadget (3 HID functions + NCM) on Linux configfs.

:func:`plan` turns a :class:`~device.usb.identity.GadgetConfig` into an ordered list of
operations; :func:`setup` applies them and :func:`teardown` undoes them in exact reverse
order (unbind UDC, remove symlinks, remove strings dirs, functions, configs, gadget dir).
Nothing is written until the config has validated and the plan is complete.

The same code runs on a real configfs and on a plain directory standing in for it: on
configfs, ``mkdir`` creates the attribute files and default groups (``strings``, ``configs``,
``functions``) and ``rmdir`` removes them; in a stand-in directory this module creates and
removes them itself. Operations marked ``implicit`` are the ones configfs does on its own.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from device.usb.identity import GadgetConfig, GadgetConfigError, ncm_macs

log = logging.getLogger(__name__)

CONFIGFS_ROOT = Path("/sys/kernel/config")
UDC_CLASS_DIR = Path("/sys/class/udc")
CONFIG_DIR = "configs/c.1"
LANG = "0x409"


@dataclass(frozen=True)
class MkDir:
    path: str
    implicit: bool = False  # a configfs default group: exists after the parent's mkdir


@dataclass(frozen=True)
class WriteAttr:
    path: str
    data: bytes


@dataclass(frozen=True)
class Symlink:
    path: str
    target: str


@dataclass(frozen=True)
class BindUdc:
    path: str
    udc: str


Op = MkDir | WriteAttr | Symlink | BindUdc


def _attr(path: str, value: str | int | bytes) -> WriteAttr:
    if isinstance(value, bytes):
        return WriteAttr(path, value)
    if isinstance(value, int):
        value = f"0x{value:04x}"
    return WriteAttr(path, f"{value}\n".encode())


def plan(config: GadgetConfig, udc: str) -> list[Op]:
    """The operations that create and bind the gadget, paths relative to the configfs root."""
    g = f"usb_gadget/{config.name}"
    c = f"{g}/{CONFIG_DIR}"
    ops: list[Op] = [
        MkDir("usb_gadget", implicit=True),
        MkDir(g),
        MkDir(f"{g}/strings", implicit=True),
        MkDir(f"{g}/configs", implicit=True),
        MkDir(f"{g}/functions", implicit=True),
        _attr(f"{g}/idVendor", config.vendor_id),
        _attr(f"{g}/idProduct", config.product_id),
        _attr(f"{g}/bcdDevice", config.bcd_device),
        _attr(f"{g}/bcdUSB", config.bcd_usb),
        MkDir(c),
        MkDir(f"{c}/strings", implicit=True),
        _attr(f"{c}/MaxPower", str(config.max_power_ma)),
    ]
    functions: list[str] = []
    for instance, f in config.hid_functions:
        d = f"{g}/functions/{instance}"
        ops += [
            MkDir(d),
            _attr(f"{d}/protocol", str(f.protocol)),
            _attr(f"{d}/subclass", str(f.subclass)),
            _attr(f"{d}/report_length", str(f.report_length)),
            # f_hid takes the descriptor length from one write() call: raw bytes, one write.
            _attr(f"{d}/report_desc", f.report_desc),
        ]
        if not f.output_report_length:
            ops.append(_attr(f"{d}/no_out_endpoint", "1"))  # saves a dwc2 OUT endpoint
        functions.append(instance)
    if config.has_ncm:
        d = f"{g}/functions/ncm.usb0"
        host_addr, dev_addr = ncm_macs(config.serial)
        ops += [MkDir(d), _attr(f"{d}/host_addr", host_addr), _attr(f"{d}/dev_addr", dev_addr)]
        functions.append("ncm.usb0")
    ops += [
        MkDir(f"{g}/strings/{LANG}"),
        _attr(f"{g}/strings/{LANG}/manufacturer", config.manufacturer),
        _attr(f"{g}/strings/{LANG}/product", config.product),
        _attr(f"{g}/strings/{LANG}/serialnumber", config.serial),
        MkDir(f"{c}/strings/{LANG}"),
        _attr(f"{c}/strings/{LANG}/configuration", config.configuration),
    ]
    ops += [Symlink(f"{c}/{name}", f"{g}/functions/{name}") for name in functions]
    ops.append(BindUdc(f"{g}/UDC", udc))
    return ops


def find_udc(class_dir: str | Path = UDC_CLASS_DIR, wanted: str | None = None) -> str:
    """The UDC to bind: ``wanted`` if present, else the first one (sorted) in ``class_dir``."""
    try:
        names = sorted(os.listdir(class_dir))
    except FileNotFoundError:
        names = []
    if not names:
        raise GadgetConfigError(
            f"no USB device controller in {class_dir}; is dwc2 loaded with dr_mode=peripheral?"
        )
    if wanted is not None and wanted not in names:
        raise GadgetConfigError(f"udc={wanted!r} not found in {class_dir}; have {names}")
    return wanted or names[0]


def is_configfs(root: str | Path) -> bool:
    """True if ``root`` is a configfs mount point (per /proc/self/mounts)."""
    target = os.path.realpath(root)
    try:
        with open("/proc/self/mounts") as fh:
            return any(line.split()[1] == target and line.split()[2] == "configfs" for line in fh)
    except OSError:
        return False


class GadgetFs:
    """Applies and reverts plan operations below ``root``."""

    def __init__(self, root: str | Path = CONFIGFS_ROOT, *, stand_in: bool | None = None):
        self.root = Path(root)
        self.stand_in = (not is_configfs(self.root)) if stand_in is None else stand_in

    def do(self, op: Op) -> None:
        p = self.root / op.path
        if isinstance(op, MkDir):
            if op.implicit and not self.stand_in:
                if not p.is_dir():
                    raise GadgetConfigError(f"{p} missing: is libcomposite loaded?")
                return
            p.mkdir(exist_ok=op.implicit)
        elif isinstance(op, WriteAttr):
            _write_once(p, op.data)
        elif isinstance(op, Symlink):
            p.symlink_to(self.root / op.target)
        else:
            _write_once(p, f"{op.udc}\n".encode())

    def undo(self, op: Op) -> None:
        p = self.root / op.path
        if isinstance(op, BindUdc):
            if p.exists():
                _write_once(p, b"\n")
            if self.stand_in:
                p.unlink(missing_ok=True)
        elif isinstance(op, Symlink):
            if p.is_symlink():
                p.unlink()
        elif isinstance(op, WriteAttr):
            if self.stand_in:
                p.unlink(missing_ok=True)
        elif (not op.implicit or self.stand_in) and p.is_dir():
            if op.implicit and any(p.iterdir()):
                return  # a default group still shared with something we did not create
            p.rmdir()


def _write_once(path: Path, data: bytes) -> None:
    # One write() per attribute, as configfs stores expect (report_desc depends on it).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        if os.write(fd, data) != len(data):
            raise OSError(f"short write to {path}")
    finally:
        os.close(fd)


def setup(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    udc_dir: str | Path = UDC_CLASS_DIR,
    *,
    stand_in: bool | None = None,
) -> list[Op]:
    """Create and bind the gadget; on failure undo what was done and re-raise."""
    ops = plan(config, find_udc(udc_dir, config.udc))
    fs = GadgetFs(root, stand_in=stand_in)
    if (fs.root / f"usb_gadget/{config.name}").exists():
        raise GadgetConfigError(f"gadget {config.name!r} already exists under {fs.root}")
    done: list[Op] = []
    try:
        for op in ops:
            fs.do(op)
            done.append(op)
    except BaseException:
        for op in reversed(done):
            fs.undo(op)
        raise
    log.info("gadget %s bound to %s", config.name, ops[-1].udc)  # type: ignore[union-attr]
    return ops


def teardown(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    *,
    stand_in: bool | None = None,
) -> None:
    """Unbind and remove the gadget, in exact reverse order of :func:`setup`."""
    fs = GadgetFs(root, stand_in=stand_in)
    for op in reversed(plan(config, udc="")):
        fs.undo(op)


def rebind(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    udc_dir: str | Path = UDC_CLASS_DIR,
) -> str:
    """Unbind and bind again (after a host reset left the gadget unconfigured)."""
    path = Path(root) / f"usb_gadget/{config.name}/UDC"
    if not path.exists():
        raise GadgetConfigError(f"gadget {config.name!r} is not set up under {root}")
    udc = find_udc(udc_dir, config.udc)
    _write_once(path, b"\n")
    _write_once(path, f"{udc}\n".encode())
    return udc
