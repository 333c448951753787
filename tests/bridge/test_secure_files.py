"""bridge.secure_files: secrets 0600 from their creation, refused with group or world bits,
state directories 0700 and refused when another user owns them or may change them."""

from __future__ import annotations

import os
import socket
import stat
from pathlib import Path

import pytest

from bridge.secure_files import (
    InsecurePermissionsError,
    bind_private_unix,
    check_private,
    ensure_private_dir,
    open_private_log,
    read_private,
    write_private,
)

NOBODY = 65534
AS_ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="chown to another uid needs root")


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


@pytest.fixture()
def umask_zero():
    """The widest umask: whatever a call creates has exactly the mode it asked for."""
    old = os.umask(0)
    try:
        yield
    finally:
        os.umask(old)


def test_write_private_is_0600_under_umask_0_and_never_replaces_without_overwrite(
        tmp_path, umask_zero):
    path = write_private(tmp_path / "device.key", "ab" * 32 + "\n")
    assert _mode(path) == 0o600 and path.read_text() == "ab" * 32 + "\n"
    with pytest.raises(FileExistsError):
        write_private(path, "other")
    assert path.read_text() == "ab" * 32 + "\n"
    # a symlink planted at the name is not followed
    os.symlink(tmp_path / "elsewhere", tmp_path / "link.key")
    with pytest.raises(FileExistsError):
        write_private(tmp_path / "link.key", "secret")
    assert not (tmp_path / "elsewhere").exists()


def test_overwrite_replaces_a_wide_file_with_a_new_private_one(tmp_path, umask_zero):
    path = tmp_path / "keys.json"
    path.write_text("old")
    path.chmod(0o644)
    old_inode = path.stat().st_ino
    write_private(path, "new", overwrite=True)
    assert path.read_text() == "new" and _mode(path) == 0o600
    assert path.stat().st_ino != old_inode  # a fresh file, not the old one chmodded
    assert [p.name for p in tmp_path.iterdir()] == ["keys.json"]  # no temporary file left


def test_a_secret_with_group_or_world_bits_is_refused_in_one_line(tmp_path):
    path = tmp_path / "keys.json"
    write_private(path, "secret")
    assert read_private(path) == b"secret"
    for mode in (0o644, 0o640, 0o604):
        path.chmod(mode)
        with pytest.raises(InsecurePermissionsError) as info:
            read_private(path, what="key store")
        line = str(info.value)
        assert "\n" not in line and f"key store {path} has mode {mode:04o}" in line
        assert f"chmod 600 {path}" in line and "--insecure-permissions" in line
        with pytest.raises(InsecurePermissionsError):
            check_private(path)
        assert read_private(path, insecure_ok=True) == b"secret"
        check_private(path, insecure_ok=True)


def test_ensure_private_dir_creates_0700_dirs_under_umask_0(tmp_path, umask_zero):
    made = ensure_private_dir(tmp_path / "a" / "b" / "state")
    assert made == (tmp_path / "a" / "b" / "state").resolve()
    for d in (tmp_path / "a", tmp_path / "a" / "b", made):
        assert _mode(d) == 0o700
    assert ensure_private_dir(made) == made  # an existing private one is accepted


def test_ensure_private_dir_refuses_a_directory_others_may_read_or_change(tmp_path):
    d = tmp_path / "state"
    d.mkdir()
    d.chmod(0o755)
    with pytest.raises(InsecurePermissionsError, match=r"has mode 0755: .*chmod 700"):
        ensure_private_dir(d)
    d.chmod(0o777)
    with pytest.raises(InsecurePermissionsError, match="has mode 0777"):
        ensure_private_dir(d)


@AS_ROOT
def test_ensure_private_dir_refuses_another_users_directory_or_parent(tmp_path):
    theirs = tmp_path / "theirs"
    theirs.mkdir(mode=0o700)
    os.chown(theirs, NOBODY, NOBODY)
    with pytest.raises(InsecurePermissionsError, match=f"owned by uid {NOBODY}, not by"):
        ensure_private_dir(theirs)
    # a directory of ours below one another user may rename entries of
    with pytest.raises(InsecurePermissionsError, match=f"its parent {theirs} .owner uid "
                                                       f"{NOBODY}"):
        ensure_private_dir(theirs / "state")
    # a root-owned sticky parent (like /tmp) is fine
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o1777)
    assert _mode(ensure_private_dir(shared / "state")) == 0o700


def test_sockets_and_logs_are_0600_when_they_appear(tmp_path, umask_zero):
    sock = bind_private_unix(tmp_path / "control.sock")
    try:
        assert _mode(tmp_path / "control.sock") == 0o600
    finally:
        sock.close()
    # a stale socket file is replaced
    sock = bind_private_unix(tmp_path / "control.sock")
    sock.close()
    assert stat.S_ISSOCK(os.lstat(tmp_path / "control.sock").st_mode)
    assert socket.AF_UNIX == sock.family
    fd = open_private_log(tmp_path / "host.log")
    os.close(fd)
    assert _mode(tmp_path / "host.log") == 0o600
    (tmp_path / "old.log").write_text("from an older version\n")
    (tmp_path / "old.log").chmod(0o644)
    os.close(open_private_log(tmp_path / "old.log"))
    assert _mode(tmp_path / "old.log") == 0o600
