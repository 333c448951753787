"""Secrets and state private to their owner from the first byte (docs/security.md).

One module for the trainer and the device alike (``bridge`` is importable by both):

- :func:`write_private` creates a secret file (a key store, a device key, an NKey seed,
  ``ready.json``) with ``O_CREAT | O_EXCL`` and mode 0600 in the same ``open``: no moment
  exists when it has wider bits, and nothing is chmodded after the write. Replacing a file
  writes a fresh private file beside it and renames it over the old one.
- :func:`read_private` and :func:`check_private` refuse a secret with group or world bits,
  as ssh refuses an "UNPROTECTED PRIVATE KEY FILE", unless the caller was given
  ``--insecure-permissions``.
- :func:`ensure_private_dir` creates a state directory 0700 and refuses one that another
  user owns, that others may read or write, or whose parents someone other than this user
  and root may change (ssh's rule for ``~/.ssh``, with root-owned sticky directories such as
  ``/tmp`` allowed as parents).
- :func:`bind_private_unix` binds a Unix socket under umask 0o177, so it is 0600 when it
  appears; :func:`open_private_log` opens a log 0600.

The umask can only remove bits from the modes asked for here, never add them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import socket
import stat
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

PRIVATE_FILE_MODE = 0o600
PRIVATE_DIR_MODE = 0o700
SOCKET_UMASK = 0o177
INSECURE_FLAG = "--insecure-permissions"
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class InsecurePermissionsError(PermissionError):
    """A secret or a state directory that others could read or change; ``str()`` is one
    line naming the path, what is wrong and the fix."""


def _octal(mode: int) -> str:
    return f"{stat.S_IMODE(mode):04o}"


def write_private(path: str | Path, data: str | bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to a new file ``path``, mode 0600 from its creation.

    Without ``overwrite`` an existing ``path`` (or a symlink there) raises FileExistsError.
    With it, the data goes to a fresh private file in the same directory, renamed over
    ``path`` once complete (readers see the old file or the whole new one). The parent
    directory must exist.
    """
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else bytes(data)
    target = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp") if overwrite else path
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC,
                 PRIVATE_FILE_MODE)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            try:
                os.replace(target, path)
            except OSError as exc:  # named by the file asked for, not the temporary one
                raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(target)
        raise
    return path


def _check_mode(path: Path, st: os.stat_result, what: str, insecure_ok: bool) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} {path}: not a regular file")
    if st.st_mode & 0o077 == 0:
        return
    if insecure_ok:
        log.warning("%s %s has mode %s (readable by others); accepted with %s", what, path,
                    _octal(st.st_mode), INSECURE_FLAG)
        return
    raise InsecurePermissionsError(
        f"{what} {path} has mode {_octal(st.st_mode)}: others may read this secret "
        f"(an unprotected private key file); run `chmod 600 {path}`, or pass {INSECURE_FLAG} "
        "to use it anyway")


def read_private(path: str | Path, *, what: str = "secret file",
                 insecure_ok: bool = False) -> bytes:
    """The bytes of the secret ``path``; InsecurePermissionsError (one line) when it has any
    group or world bit and ``insecure_ok`` is false. The mode checked is the open file's, so
    it cannot change between the check and the read."""
    path = Path(path)
    fd = os.open(path, os.O_RDONLY | _CLOEXEC)
    with os.fdopen(fd, "rb") as f:
        _check_mode(path, os.fstat(f.fileno()), what, insecure_ok)
        return f.read()


def check_private(path: str | Path, *, what: str = "secret file",
                  insecure_ok: bool = False) -> None:
    """Refuse the secret ``path`` as :func:`read_private` would, for a file that a library
    reads by its name (nats-py's NKey seed)."""
    path = Path(path)
    _check_mode(path, os.stat(path), what, insecure_ok)


def _trusted_parent(st: os.stat_result) -> bool:
    """A directory only this user or root may change entries of."""
    if st.st_uid not in (0, os.geteuid()):
        return False
    return st.st_mode & 0o022 == 0 or (bool(st.st_mode & stat.S_ISVTX) and st.st_uid == 0)


def ensure_private_dir(path: str | Path, *, what: str = "state directory") -> Path:
    """Create ``path`` (and missing parents) mode 0700, or check the one there; its real path.

    Refused, in one line (InsecurePermissionsError): a directory owned by another user, one
    with any group or world bit, or one below a directory that a user other than this one
    and root may change (a root-owned sticky directory such as ``/tmp`` is fine).
    """
    absolute = Path(os.path.abspath(path))
    missing = []
    probe = absolute
    while not probe.exists() and probe != probe.parent:
        missing.append(probe)
        probe = probe.parent
    for d in reversed(missing):
        with contextlib.suppress(FileExistsError):
            os.mkdir(d, PRIVATE_DIR_MODE)
    real = Path(os.path.realpath(absolute))
    st = os.stat(real)
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(f"{what} {real}: not a directory")
    if st.st_uid != os.geteuid():
        raise InsecurePermissionsError(
            f"{what} {real} is owned by uid {st.st_uid}, not by this user (uid "
            f"{os.geteuid()}): whoever made it can change what runs from it; remove it or "
            "use a directory of your own")
    if st.st_mode & 0o077:
        raise InsecurePermissionsError(
            f"{what} {real} has mode {_octal(st.st_mode)}: others may read or change it; "
            f"run `chmod 700 {real}`")
    for parent in real.parents:
        pst = os.stat(parent)
        if not _trusted_parent(pst):
            raise InsecurePermissionsError(
                f"{what} {real}: its parent {parent} (owner uid {pst.st_uid}, mode "
                f"{_octal(pst.st_mode)}) may be changed by another user, who could swap the "
                "directory; put it in a directory only you and root can change")
    return real


def private_subdir(parent: Path, name: str) -> Path:
    """``parent/name`` inside an already checked private directory, created 0700."""
    d = parent / name
    d.mkdir(mode=PRIVATE_DIR_MODE, exist_ok=True)
    return d


@contextlib.contextmanager
def private_umask(mask: int = SOCKET_UMASK) -> Iterator[None]:
    """The process umask set to ``mask`` inside the block (it only narrows modes)."""
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def bind_private_unix(path: str | Path) -> socket.socket:
    """A Unix stream socket bound at ``path`` under umask 0o177: mode 0600 when it appears,
    never chmodded after. An existing socket file there is removed first."""
    path = str(path)
    with contextlib.suppress(FileNotFoundError):
        if stat.S_ISSOCK(os.lstat(path).st_mode):
            os.unlink(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        with private_umask():
            sock.bind(path)
    except BaseException:
        sock.close()
        raise
    return sock


def open_private_log(path: str | Path) -> int:
    """A descriptor appending to the log ``path``, created 0600; an existing log with wider
    bits (from an older version) is narrowed before anything more is written to it."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | _NOFOLLOW | _CLOEXEC,
                 PRIVATE_FILE_MODE)
    if os.fstat(fd).st_mode & 0o077:
        os.fchmod(fd, PRIVATE_FILE_MODE)
    return fd
