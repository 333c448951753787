"""The configfs operations the gadget code uses, on the kernel's configfs or on a stand-in.

:class:`OsConfigFs` passes each operation to the kernel. :class:`StandInConfigFs` performs
the same operations on a plain directory and applies the rules the kernel's ``usb_gadget``
configfs applies (drivers/usb/gadget/configfs.c, fs/configfs/dir.c), so code that works on
the stand-in works on the device:

* ``mkdir`` of a gadget, config, function or strings language creates its attribute files
  and default groups (``strings``, ``configs``, ``functions``, ``os_desc``; a config's
  ``strings``); ``mkdir`` anywhere else is ``EPERM``, of an existing directory ``EEXIST``,
  of a function type no module provides ``ENOENT``, of a malformed name ``EINVAL``.
* ``rmdir`` removes a directory with its attribute files and default groups, but is
  ``ENOTEMPTY`` while it holds symlinks or directories made by ``mkdir``, ``EBUSY`` while a
  symlink points at it, and ``EPERM`` on a default group.
* Attribute files cannot be created or unlinked (``ENOENT``, ``EPERM``); a function's
  attributes are ``EBUSY`` once the function is linked into a config.
* Symlinks go only from a config to a function of the same gadget (each function once per
  config) or from ``os_desc`` to a config, else ``EPERM``/``EEXIST``; removing one of a
  bound gadget unbinds the gadget first, as the kernel does. ``os_desc`` takes one config
  only (``os_desc_link``: ``EBUSY`` once one is linked, ``EINVAL`` for another gadget's).
* The Microsoft OS descriptor attributes parse and read back as the kernel's store and show
  functions do (:data:`ATTR_STORES`): ``os_desc/use`` is a kstrtobool (``EINVAL``),
  ``os_desc/b_vendor_code`` a kstrtou8 (``EINVAL``/``ERANGE``, reads ``0x%02x``),
  ``os_desc/qw_sign`` keeps 7 characters, and a function's
  ``os_desc/interface.NAME/compatible_id`` (and ``sub_compatible_id``) copy at most 8 bytes
  over the 8 stored, which read back whole.
* Writing ``UDC``: a name binds (``EBUSY`` if already bound, the controller is unknown or in
  use, or a config has no function); an empty line unbinds (``ENODEV`` if not bound).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

SUBSYSTEM = "usb_gadget"

#: Attribute files each kind of directory gets from the kernel, with the value a fresh one
#: reads back (only their presence matters to the gadget code).
GADGET_ATTRS = {
    "UDC": b"\n", "idVendor": b"0x0000\n", "idProduct": b"0x0000\n",
    "bcdDevice": b"0x0000\n", "bcdUSB": b"0x0200\n", "bDeviceClass": b"0x00\n",
    "bDeviceSubClass": b"0x00\n", "bDeviceProtocol": b"0x00\n",
    "bMaxPacketSize0": b"0x40\n", "max_speed": b"super-speed-plus\n",
}  # fmt: skip
GADGET_GROUPS = ("configs", "functions", "strings", "os_desc")
OS_DESC_ATTRS = {"use": b"0\n", "b_vendor_code": b"0x00\n", "qw_sign": b"\n"}
GADGET_STRINGS_ATTRS = {"manufacturer": b"\n", "product": b"\n", "serialnumber": b"\n"}
CONFIG_ATTRS = {"MaxPower": b"2\n", "bmAttributes": b"0x80\n"}
CONFIG_STRINGS_ATTRS = {"configuration": b"\n"}
FUNCTION_ATTRS: dict[str, dict[str, bytes]] = {
    "hid": {
        "protocol": b"0\n", "subclass": b"0\n", "report_length": b"0\n",
        "report_desc": b"", "no_out_endpoint": b"0\n", "dev": b"0:0\n",
    },
    "ncm": {
        "dev_addr": b"\n", "host_addr": b"\n", "qmult": b"5\n", "ifname": b"usb%d\n",
        "max_segment_size": b"1514\n",
    },
}  # fmt: skip
#: Default groups inside a function directory, by function type: f_ncm.c calls
#: usb_os_desc_prepare_interf_dir() with the interface name "ncm".
FUNCTION_GROUPS = {"ncm": ("os_desc", "os_desc/interface.ncm")}
#: Attributes of those default groups (configfs.c, interf_grp_attrs: 8-byte ids, zeroed).
FUNCTION_GROUP_ATTRS = {
    "os_desc/interface.ncm": {"compatible_id": b"\x00" * 8, "sub_compatible_id": b"\x00" * 8},
}
OS_STRING_QW_SIGN_LEN = 14  # include/linux/usb/composite.h: 7 UTF-16 characters


def _kstrtobool(data: bytes) -> bool:
    """lib/kstrtox.c kstrtobool (6.x): y/t/1/on true, n/f/0/off false (either case), by the
    first one or two characters; anything else EINVAL."""
    s = data[:2].lower()
    if s[:1] in (b"y", b"t", b"1") or s == b"on":
        return True
    if s[:1] in (b"n", b"f", b"0") or s == b"of":
        return False
    raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))


def _kstrtou8(data: bytes) -> int:
    """lib/kstrtox.c kstrtou8 with base 0: 0x hex, 0 octal, else decimal; one trailing
    newline; EINVAL if not a number, ERANGE above 255."""
    text = data.decode("ascii", errors="replace")
    text = text[:-1] if text.endswith("\n") else text
    m = re.fullmatch(r"\+?(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)", text)
    if not m:
        raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))
    digits = m.group(1)
    value = int(digits, 16 if digits[:2].lower() == "0x" else 8 if digits[0] == "0" else 10)
    if value > 0xFF:
        raise OSError(errno.ERANGE, os.strerror(errno.ERANGE))
    return value


def _store_use(old: bytes, data: bytes) -> bytes:
    # configfs.c os_desc_use_store: kstrtobool; os_desc_use_show: "%d\n".
    return b"1\n" if _kstrtobool(data) else b"0\n"


def _store_vendor_code(old: bytes, data: bytes) -> bytes:
    # configfs.c os_desc_b_vendor_code_store: kstrtou8(page, 0); show: "0x%02x\n".
    return f"0x{_kstrtou8(data):02x}\n".encode()


def _store_qw_sign(old: bytes, data: bytes) -> bytes:
    # configfs.c os_desc_qw_sign_store: l = min(len, OS_STRING_QW_SIGN_LEN >> 1), a newline
    # at l - 1 dropped, converted to UTF-16; show converts back up to a NUL and adds "\n".
    n = min(len(data), OS_STRING_QW_SIGN_LEN >> 1)
    if n and data[n - 1:n] == b"\n":
        n -= 1
    try:
        text = data[:n].decode("utf-8")
    except UnicodeDecodeError:
        raise OSError(errno.EINVAL, os.strerror(errno.EINVAL)) from None
    return text.split("\x00")[0].encode() + b"\n"


def _store_compat_id(old: bytes, data: bytes) -> bytes:
    # configfs.c interf_grp_compatible_id_store (and sub_compatible_id): l = min(8, len), a
    # newline at l - 1 dropped, memcpy over the stored 8 bytes; show returns all 8.
    n = min(8, len(data))
    if n and data[n - 1:n] == b"\n":
        n -= 1
    return data[:n] + old[n:8]


#: How the kernel stores a write to these attributes: (kind of path, attribute) -> store.
#: ``os_desc`` is the gadget's; ``interface`` a function's ``os_desc/interface.NAME``.
ATTR_STORES = {
    ("os_desc", "use"): _store_use,
    ("os_desc", "b_vendor_code"): _store_vendor_code,
    ("os_desc", "qw_sign"): _store_qw_sign,
    ("interface", "compatible_id"): _store_compat_id,
    ("interface", "sub_compatible_id"): _store_compat_id,
}


class ConfigFs(Protocol):
    """What the gadget code does to configfs; paths are relative to the configfs root."""

    root: Path

    def mkdir(self, path: str) -> None: ...
    def rmdir(self, path: str) -> None: ...
    def symlink(self, target: str, path: str) -> None: ...
    def unlink(self, path: str) -> None: ...
    def write(self, path: str, data: bytes) -> None: ...
    def read(self, path: str) -> bytes: ...
    def listdir(self, path: str) -> list[str]: ...
    def is_dir(self, path: str) -> bool: ...
    def is_link(self, path: str) -> bool: ...
    def exists(self, path: str) -> bool: ...
    def readlink(self, path: str) -> str: ...


class OsConfigFs:
    """The kernel's configfs mounted at ``root``: every rule is the kernel's own."""

    def __init__(self, root: str | Path):
        self.root = Path(os.path.abspath(root))

    def _p(self, path: str) -> Path:
        return self.root / path

    def mkdir(self, path: str) -> None:
        os.mkdir(self._p(path))

    def rmdir(self, path: str) -> None:
        os.rmdir(self._p(path))

    def symlink(self, target: str, path: str) -> None:
        os.symlink(self._p(target), self._p(path))

    def unlink(self, path: str) -> None:
        os.unlink(self._p(path))

    def write(self, path: str, data: bytes) -> None:
        # One write() per attribute, as configfs stores expect (report_desc depends on it).
        fd = os.open(self._p(path), os.O_WRONLY)
        try:
            if os.write(fd, data) != len(data):
                raise OSError(errno.EIO, f"short write to {self._p(path)}")
        finally:
            os.close(fd)

    def read(self, path: str) -> bytes:
        return self._p(path).read_bytes()

    def listdir(self, path: str) -> list[str]:
        return sorted(os.listdir(self._p(path)))

    def is_dir(self, path: str) -> bool:
        p = self._p(path)
        return p.is_dir() and not p.is_symlink()

    def is_link(self, path: str) -> bool:
        return self._p(path).is_symlink()

    def exists(self, path: str) -> bool:
        return os.path.lexists(self._p(path))

    def readlink(self, path: str) -> str:
        target = Path(os.path.normpath(self._p(path).parent / os.readlink(self._p(path))))
        return str(target.relative_to(self.root))


def _error(code: int, path: Path, why: str = "") -> OSError:
    text = os.strerror(code) + (f" ({why})" if why else "")
    return OSError(code, text, str(path))


class StandInConfigFs(OsConfigFs):
    """A plain directory behaving as configfs with libcomposite loaded (see module doc).

    ``udcs`` names the device controllers a gadget may bind to; ``None`` accepts any name.
    """

    def __init__(self, root: str | Path, udcs: Iterable[str] | None = None):
        super().__init__(root)
        self.udcs = None if udcs is None else frozenset(udcs)
        (self.root / SUBSYSTEM).mkdir(parents=True, exist_ok=True)

    # -- what the kernel knows from a path's position --------------------------------------

    @staticmethod
    def _made_kind(parts: tuple[str, ...]) -> str | None:
        """The kind of directory ``mkdir`` may create at ``parts``, else None."""
        if len(parts) < 2 or parts[0] != SUBSYSTEM:
            return None
        tail = parts[2:]
        if not tail:
            return "gadget"
        if len(tail) == 2 and tail[0] in ("strings", "configs", "functions"):
            return {"strings": "gadget_lang", "configs": "config", "functions": "function"}[
                tail[0]
            ]
        if len(tail) == 4 and tail[0] == "configs" and tail[2] == "strings":
            return "config_lang"
        return None

    @staticmethod
    def _parts(path: str) -> tuple[str, ...]:
        return tuple(p for p in Path(path).parts if p not in ("", "."))

    def _gadget_of(self, parts: tuple[str, ...]) -> str | None:
        return "/".join(parts[:2]) if len(parts) >= 2 and parts[0] == SUBSYSTEM else None

    def _links_into(self, gadget: str) -> list[tuple[str, str]]:
        """(link, target) for every symlink in ``gadget``'s configs and os_desc."""
        out = []
        holders = [f"{gadget}/os_desc"] + [
            f"{gadget}/configs/{c}" for c in self.listdir(f"{gadget}/configs")
        ]
        for holder in holders:
            for name in self.listdir(holder):
                if self.is_link(f"{holder}/{name}"):
                    out.append((f"{holder}/{name}", self.readlink(f"{holder}/{name}")))
        return out

    def _bound(self, gadget: str) -> bool:
        return self.read(f"{gadget}/UDC").strip() != b""

    # -- operations -------------------------------------------------------------------------

    def mkdir(self, path: str) -> None:
        parts, p = self._parts(path), self._p(path)
        if os.path.lexists(p):
            raise _error(errno.EEXIST, p)
        if not p.parent.is_dir():
            raise _error(errno.ENOENT, p)
        kind = self._made_kind(parts)
        if kind is None:
            raise _error(errno.EPERM, p, "not a group that makes children")
        name = parts[-1]
        attrs: dict[str, bytes]
        groups: tuple[str, ...] = ()
        if kind == "gadget":
            attrs, groups = GADGET_ATTRS, GADGET_GROUPS
        elif kind in ("gadget_lang", "config_lang"):
            if not re.fullmatch(r"0x[0-9a-fA-F]{1,4}", name):
                raise _error(errno.EINVAL, p, "language must be 0xNNNN")
            attrs = GADGET_STRINGS_ATTRS if kind == "gadget_lang" else CONFIG_STRINGS_ATTRS
        elif kind == "config":
            m = re.fullmatch(r"[^.]+\.([0-9]+)", name)
            if not m or int(m.group(1)) == 0:
                raise _error(errno.EINVAL, p, "config name must be <label>.<number>")
            attrs, groups = CONFIG_ATTRS, ("strings",)
        else:
            ftype, dot, instance = name.partition(".")
            if not dot or not instance:
                raise _error(errno.EINVAL, p, "function name must be <type>.<instance>")
            if ftype not in FUNCTION_ATTRS:
                raise _error(errno.ENOENT, p, f"no usb_f_{ftype} function registered")
            attrs, groups = FUNCTION_ATTRS[ftype], FUNCTION_GROUPS.get(ftype, ())
        p.mkdir()
        for g in groups:
            (p / g).mkdir()
        if kind == "function":
            for g, group_attrs in FUNCTION_GROUP_ATTRS.items():
                if g in groups:
                    for attr, value in group_attrs.items():
                        (p / g / attr).write_bytes(value)
        if kind == "gadget":
            for attr, value in OS_DESC_ATTRS.items():
                (p / "os_desc" / attr).write_bytes(value)
        for attr, value in attrs.items():
            (p / attr).write_bytes(value)

    def rmdir(self, path: str) -> None:
        parts, p = self._parts(path), self._p(path)
        if not os.path.lexists(p):
            raise _error(errno.ENOENT, p)
        if p.is_symlink() or not p.is_dir():
            raise _error(errno.ENOTDIR, p)
        if self._made_kind(parts) is None:
            raise _error(errno.EPERM, p, "a default group goes with its parent")
        gadget = self._gadget_of(parts)
        if gadget and gadget != "/".join(parts):
            if any(target == "/".join(parts) for _, target in self._links_into(gadget)):
                raise _error(errno.EBUSY, p, "a symlink points at it")
        for dirpath, dirnames, filenames in os.walk(p):
            for n in dirnames + filenames:
                child = Path(dirpath) / n
                rel = self._parts(str(child.relative_to(self.root)))
                if child.is_symlink() or (child.is_dir() and self._made_kind(rel)):
                    raise _error(errno.ENOTEMPTY, p, f"holds {child.relative_to(p)}")
        shutil.rmtree(p)

    def symlink(self, target: str, path: str) -> None:
        parts, tparts, p = self._parts(path), self._parts(target), self._p(path)
        if os.path.lexists(p):
            raise _error(errno.EEXIST, p)
        gadget = self._gadget_of(parts)
        holder = parts[:-1]
        from_config = self._made_kind(holder) == "config"
        from_os_desc = len(holder) == 3 and holder[2] == "os_desc"
        wanted = "function" if from_config else "config" if from_os_desc else None
        if from_os_desc and self._made_kind(tparts) == "config":
            # configfs.c os_desc_link: the config must be one of this gadget's (EINVAL), and
            # the gadget has one os_desc config (EBUSY once one is linked).
            if self._gadget_of(tparts) != gadget:
                raise _error(errno.EINVAL, p, "not a config of this gadget")
            if not self.is_dir(target):
                raise _error(errno.ENOENT, self._p(target))
            holder_path = "/".join(holder)
            if any(self.is_link(f"{holder_path}/{n}") for n in self.listdir(holder_path)):
                raise _error(errno.EBUSY, p, "os_desc already has its config")
        if (
            wanted is None
            or self._gadget_of(tparts) != gadget
            or self._made_kind(tparts) != wanted
        ):
            raise _error(errno.EPERM, p, "links go from a config to a function of its gadget")
        if not self.is_dir(target):
            raise _error(errno.ENOENT, self._p(target))
        holder_path = "/".join(holder)
        for name in self.listdir(holder_path):
            link = f"{holder_path}/{name}"
            if self.is_link(link) and self.readlink(link) == "/".join(tparts):
                raise _error(errno.EEXIST, p, f"already linked as {name}")
        os.symlink(self._p(target), p)

    def unlink(self, path: str) -> None:
        parts, p = self._parts(path), self._p(path)
        if not os.path.lexists(p):
            raise _error(errno.ENOENT, p)
        if not p.is_symlink():
            raise _error(errno.EISDIR if p.is_dir() else errno.EPERM, p)
        gadget = self._gadget_of(parts)
        holder = parts[:-1]
        linked = self._made_kind(holder) == "config" or holder[2:] == ("os_desc",)
        if gadget and linked and self._bound(gadget):
            (self.root / gadget / "UDC").write_bytes(b"\n")  # the kernel unbinds first
        p.unlink()

    def write(self, path: str, data: bytes) -> None:
        parts, p = self._parts(path), self._p(path)
        if not os.path.lexists(p):
            raise _error(errno.ENOENT, p, "configfs attributes cannot be created")
        if p.is_dir():
            raise _error(errno.EISDIR, p)
        gadget = self._gadget_of(parts)
        if gadget and len(parts) == 3 and parts[2] == "UDC":
            self._write_udc(gadget, p, data)
            return
        if gadget and len(parts) == 5 and self._made_kind(parts[:4]) == "function":
            function = "/".join(parts[:4])
            if any(target == function for _, target in self._links_into(gadget)):
                raise _error(errno.EBUSY, p, "the function is linked into a config")
        store = ATTR_STORES.get((self._attr_group(parts), parts[-1])) if gadget else None
        if store is not None:
            try:
                data = store(p.read_bytes(), data)
            except OSError as e:
                raise _error(e.errno, p, f"the kernel's store refuses {data!r}") from None
        p.write_bytes(data)

    def _attr_group(self, parts: tuple[str, ...]) -> str | None:
        """"os_desc" for a gadget's os_desc attribute, "interface" for a function's
        os_desc/interface.NAME attribute, else None."""
        if len(parts) == 4 and parts[2] == "os_desc":
            return "os_desc"
        if (len(parts) == 7 and self._made_kind(parts[:4]) == "function"
                and parts[4] == "os_desc" and parts[5].startswith("interface.")):
            return "interface"
        return None

    def _write_udc(self, gadget: str, p: Path, data: bytes) -> None:
        name = data.decode(errors="replace").rstrip("\n")
        if name in ("", "none"):
            if not self._bound(gadget):
                raise _error(errno.ENODEV, p, "the gadget is not bound")
            p.write_bytes(b"\n")
            return
        if self._bound(gadget):
            raise _error(errno.EBUSY, p, "the gadget is already bound")
        if self.udcs is not None and name not in self.udcs:
            raise _error(errno.EBUSY, p, f"no available UDC {name!r}")
        for other in self.listdir(SUBSYSTEM):
            o = f"{SUBSYSTEM}/{other}"
            if o != gadget and self.read(f"{o}/UDC").strip() == name.encode():
                raise _error(errno.EBUSY, p, f"UDC {name!r} is in use by {other!r}")
        configs = self.listdir(f"{gadget}/configs")
        if not configs:
            raise _error(errno.EBUSY, p, "bind failed: the gadget has no config")
        for c in configs:
            holder = f"{gadget}/configs/{c}"
            if not any(self.is_link(f"{holder}/{n}") for n in self.listdir(holder)):
                raise _error(errno.EBUSY, p, f"bind failed: config {c} has no function")
        p.write_bytes(f"{name}\n".encode())

    def snapshot(self) -> dict[str, bytes | str | None]:
        """Everything below the root: file contents, ``"-> target"`` for links, None for dirs."""
        out: dict[str, bytes | str | None] = {}
        for dirpath, dirnames, filenames in os.walk(self.root):
            for n in sorted(dirnames + filenames):
                child = Path(dirpath) / n
                rel = str(child.relative_to(self.root))
                if child.is_symlink():
                    out[rel] = "-> " + self.readlink(rel)
                elif child.is_dir():
                    out[rel] = None
                else:
                    out[rel] = child.read_bytes()
        return dict(sorted(out.items()))


def is_configfs(root: str | Path) -> bool:
    """True if ``root`` is a configfs mount point (per /proc/self/mounts)."""
    target = os.path.realpath(root)
    try:
        with open("/proc/self/mounts") as fh:
            return any(
                len(f := line.split()) > 2 and f[1] == target and f[2] == "configfs" for line in fh
            )
    except OSError:
        return False


def open_configfs(root: str | Path, udcs: Iterable[str] | None = None) -> ConfigFs:
    """The kernel's configfs if ``root`` is one, else a :class:`StandInConfigFs` there."""
    return OsConfigFs(root) if is_configfs(root) else StandInConfigFs(root, udcs)
