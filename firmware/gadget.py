"""Composite USB gadget (3 HID functions + NCM) on Linux configfs.

:func:`plan` turns a :class:`~device.usb.identity.GadgetConfig` into an ordered list of
operations and :func:`setup` applies them. :func:`teardown` removes the gadget as it exists
in configfs, not as a config describes it, in the kernel's order (unbind, links, configs'
strings, configs, functions, strings, gadget), so it recovers a gadget that is bound,
unbound, half-built or built from an older config; :func:`rebind` leaves the gadget bound
from any of those states. Nothing is written until the config has validated and the plan is
complete.

All of it goes through :class:`~firmware.configfs.ConfigFs`: the kernel's configfs on the
device, or a stand-in directory that applies the kernel's rules. Operations marked
``implicit`` are the ones configfs does on its own (default groups made by a parent's mkdir).
"""

from __future__ import annotations

import errno
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from device.usb.identity import GadgetConfig, GadgetConfigError, ncm_macs
from firmware.configfs import ConfigFs, open_configfs

log = logging.getLogger(__name__)

CONFIGFS_ROOT = Path("/sys/kernel/config")
UDC_CLASS_DIR = Path("/sys/class/udc")
CONFIG_DIR = "configs/c.1"
LANG = "0x409"
#: Microsoft OS 1.0 descriptors (Documentation/usb/gadget-testing.rst, "NCM function" and
#: Documentation/ABI/testing/configfs-usb-gadget, os_desc): composite.c answers the host's
#: GET_DESCRIPTOR for string 0xEE with ``qw_sign`` and the vendor request ``b_vendor_code``
#: with each interface's compatible id; "WINNCM" binds Windows 10's UsbNcm.sys driver.
OS_DESC_VENDOR_CODE = 0xCD
OS_DESC_SIGN = "MSFT100"
NCM_COMPATIBLE_ID = b"WINNCM\x00\x00"  # the 8 bytes configfs stores and reads back
#: Device class 0xEF/0x02/0x01 ("Miscellaneous, Interface Association Descriptor"): NCM's two
#: interfaces come with an IAD, and Windows' composite driver honours IADs only on a device
#: that declares these class codes.
IAD_DEVICE_CLASS = (0xEF, 0x02, 0x01)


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
    if config.has_ncm:
        cls, sub, proto = IAD_DEVICE_CLASS
        ops += [
            _attr(f"{g}/bDeviceClass", f"0x{cls:02x}"),
            _attr(f"{g}/bDeviceSubClass", f"0x{sub:02x}"),
            _attr(f"{g}/bDeviceProtocol", f"0x{proto:02x}"),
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
        host_addr, dev_addr = ncm_macs(config.serial_number)
        ops += [
            MkDir(d),
            MkDir(f"{d}/os_desc", implicit=True),
            MkDir(f"{d}/os_desc/interface.ncm", implicit=True),
            _attr(f"{d}/host_addr", host_addr),
            _attr(f"{d}/dev_addr", dev_addr),
            _attr(f"{d}/os_desc/interface.ncm/compatible_id", NCM_COMPATIBLE_ID),
        ]
        functions.append("ncm.usb0")
    ops += [
        MkDir(f"{g}/strings/{LANG}"),
        _attr(f"{g}/strings/{LANG}/manufacturer", config.manufacturer),
        _attr(f"{g}/strings/{LANG}/product", config.product),
        _attr(f"{g}/strings/{LANG}/serialnumber", config.serial_number),
        MkDir(f"{c}/strings/{LANG}"),
        _attr(f"{c}/strings/{LANG}/configuration", config.configuration),
    ]
    ops += [Symlink(f"{c}/{name}", f"{g}/functions/{name}") for name in functions]
    if config.has_ncm:
        # Values written as the kernel's show() prints them, so is_built can compare.
        ops += [
            MkDir(f"{g}/os_desc", implicit=True),
            _attr(f"{g}/os_desc/use", "1"),
            _attr(f"{g}/os_desc/b_vendor_code", f"0x{OS_DESC_VENDOR_CODE:02x}"),
            _attr(f"{g}/os_desc/qw_sign", OS_DESC_SIGN),
            Symlink(f"{g}/os_desc/{CONFIG_DIR.split('/')[-1]}", c),
        ]
    ops.append(BindUdc(f"{g}/UDC", udc))
    return ops


def find_udc(class_dir: str | Path = UDC_CLASS_DIR, wanted: str | None = None) -> str:
    """The UDC to bind: ``wanted`` if present, else the first one (sorted) in ``class_dir``."""
    names = _udcs(class_dir)
    if not names:
        raise GadgetConfigError(
            f"no USB device controller in {class_dir}; is dwc2 loaded with dr_mode=peripheral?"
        )
    if wanted is not None and wanted not in names:
        raise GadgetConfigError(f"udc={wanted!r} not found in {class_dir}; have {names}")
    return wanted or names[0]


def _udcs(class_dir: str | Path) -> list[str]:
    try:
        return sorted(os.listdir(class_dir))
    except FileNotFoundError:
        return []


def apply(fs: ConfigFs, op: Op) -> None:
    """Perform one plan operation."""
    if isinstance(op, MkDir):
        if op.implicit:
            if not fs.is_dir(op.path):
                raise GadgetConfigError(f"{fs.root / op.path} missing: is libcomposite loaded?")
            return
        fs.mkdir(op.path)
    elif isinstance(op, WriteAttr):
        fs.write(op.path, op.data)
    elif isinstance(op, Symlink):
        fs.symlink(op.target, op.path)
    else:
        fs.write(op.path, f"{op.udc}\n".encode())


@dataclass(frozen=True)
class Unbind:
    """Write an empty line to the gadget's ``UDC`` attribute at ``path``."""

    path: str


@dataclass(frozen=True)
class Unlink:
    """Remove a config -> function or os_desc -> config symlink."""

    path: str


@dataclass(frozen=True)
class RmDir:
    """Remove a directory configfs made on mkdir (with its attributes and default groups)."""

    path: str


Step = Unbind | Unlink | RmDir


def removal_steps(fs: ConfigFs, name: str) -> list[Step]:
    """How to remove the gadget ``name`` as it exists in ``fs`` now, in the kernel's order.

    Read from configfs, not from any config: unbind, remove the os_desc and config ->
    function links, the configs' strings, the configs, the functions, the gadget's strings,
    then the gadget (Documentation/usb/gadget_configfs.rst, "Cleaning up").
    """
    g = f"usb_gadget/{name}"
    if not fs.is_dir(g):
        return []

    def children(d: str, *, links: bool = False) -> list[str]:
        if not fs.is_dir(d):
            return []
        names = [n for n in fs.listdir(d) if (fs.is_link if links else fs.is_dir)(f"{d}/{n}")]
        return [f"{d}/{n}" for n in reversed(names)]

    configs = children(f"{g}/configs")
    steps: list[Step] = [Unbind(f"{g}/UDC")] if fs.exists(f"{g}/UDC") else []
    steps += [Unlink(p) for p in children(f"{g}/os_desc", links=True)]
    steps += [Unlink(p) for c in configs for p in children(c, links=True)]
    steps += [RmDir(p) for c in configs for p in children(f"{c}/strings")]
    steps += [RmDir(c) for c in configs]
    steps += [RmDir(p) for p in children(f"{g}/functions")]
    steps += [RmDir(p) for p in children(f"{g}/strings")]
    steps.append(RmDir(g))
    return steps


def remove(fs: ConfigFs, step: Step) -> None:
    """Perform one removal step; an unbound gadget's ENODEV on unbind means done."""
    if isinstance(step, Unbind):
        try:
            fs.write(step.path, b"\n")
        except OSError as e:
            if e.errno != errno.ENODEV:
                raise
    elif isinstance(step, Unlink):
        fs.unlink(step.path)
    else:
        fs.rmdir(step.path)


def is_built(fs: ConfigFs, name: str, ops: list[Op]) -> bool:
    """True if configfs holds exactly what ``ops`` builds as gadget ``name``, bound or not."""
    have = {s.path for s in removal_steps(fs, name) if not isinstance(s, Unbind)}
    want = {
        op.path for op in ops
        if isinstance(op, Symlink) or (isinstance(op, MkDir) and not op.implicit)
    }  # fmt: skip
    if have != want:
        return False
    try:
        for op in ops:
            if isinstance(op, WriteAttr) and fs.read(op.path) != op.data:
                return False
            if isinstance(op, Symlink) and fs.readlink(op.path) != op.target:
                return False
    except OSError:
        return False
    return True


def setup(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    udc_dir: str | Path = UDC_CLASS_DIR,
    *,
    fs: ConfigFs | None = None,
    replace: bool = True,
) -> list[Op]:
    """Create and bind the gadget and return the operations done.

    A gadget of the same name that already exists (bound, unbound, half-built or built from
    another config) is first removed as it stands, unless ``replace`` is false. On failure
    whatever was built is removed again and the error re-raised.
    """
    udc = find_udc(udc_dir, config.udc)
    ops = plan(config, udc)
    fs = fs or open_configfs(root, _udcs(udc_dir))
    _check_udc_free(fs, config.name, udc)
    if fs.exists(f"usb_gadget/{config.name}"):
        if not replace:
            raise GadgetConfigError(f"gadget {config.name!r} already exists under {fs.root}")
        log.info("gadget %s exists; removing it before setup", config.name)
        _teardown(fs, config.name)
    try:
        for op in ops:
            apply(fs, op)
    except BaseException:
        try:
            _teardown(fs, config.name)
        except OSError as e:
            log.error("could not remove the half-built gadget %s: %s", config.name, e)
        raise
    log.info("gadget %s bound to %s", config.name, ops[-1].udc)  # type: ignore[union-attr]
    return ops


def _check_udc_free(fs: ConfigFs, name: str, udc: str) -> None:
    for other in fs.listdir("usb_gadget") if fs.is_dir("usb_gadget") else []:
        path = f"usb_gadget/{other}/UDC"
        if other != name and fs.exists(path) and fs.read(path).strip() == udc.encode():
            raise GadgetConfigError(
                f"udc={udc!r} is bound to another gadget, {other!r}; tear that one down first"
            )


def teardown(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    *,
    fs: ConfigFs | None = None,
) -> list[Step]:
    """Unbind and remove the gadget called ``config.name``, whatever it holds now.

    Only the name comes from ``config``: what is removed is what exists in configfs, so a
    gadget built from an older config, or left half-built, goes too. Nothing there: no-op.
    """
    return _teardown(fs or open_configfs(root), config.name)


def _teardown(fs: ConfigFs, name: str) -> list[Step]:
    steps = removal_steps(fs, name)
    for step in steps:
        remove(fs, step)
    if steps:
        log.info("gadget %s unbound and removed", name)
    return steps


def rebind(
    config: GadgetConfig,
    root: str | Path = CONFIGFS_ROOT,
    udc_dir: str | Path = UDC_CLASS_DIR,
    *,
    fs: ConfigFs | None = None,
) -> str:
    """Leave the gadget of ``config`` bound afresh, from any state; return the UDC.

    A gadget that matches ``config`` is unbound (if bound) and bound again, which makes the
    host enumerate it anew after a reset left it unconfigured. One that is missing,
    half-built or built from another config is rebuilt by :func:`setup`.
    """
    udc = find_udc(udc_dir, config.udc)
    ops = plan(config, udc)
    fs = fs or open_configfs(root, _udcs(udc_dir))
    if not is_built(fs, config.name, ops):
        log.warning("gadget %s is missing or differs from its config; rebuilding", config.name)
        setup(config, root, udc_dir, fs=fs)
        return udc
    udc_path = f"usb_gadget/{config.name}/UDC"
    remove(fs, Unbind(udc_path))
    fs.write(udc_path, f"{udc}\n".encode())
    return udc
