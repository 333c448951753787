"""FilesEnv on the real host: PCManFM on Xvfb in its sandbox, played only through HID.

The teacher deletes a file and the disk says so; the file manager, driven out of the tree and
told to create a folder there, cannot, and random play leaves everything beside the tree as
it was; one task is played end to end through `pinfactory device run`; `fileshost run`
leaves no process and no tree behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trainer.hosts.fileshost.file_manager import missing_programs

pytest.importorskip("Xlib")
if missing_programs():
    pytest.skip("the files host needs " + ", ".join(missing_programs())
                + " (scripts/setup.sh installs them)", allow_module_level=True)

from trainer.hosts.fileshost.device_play import (  # noqa: E402
    TeacherHandler,
    TeacherServer,
    play_files_device,
    write_device_config,
)
from trainer.hosts.fileshost.files_env import FilesEnv  # noqa: E402
from trainer.hosts.fileshost.files_teacher import FilesTeacher, Move, play_files_episode  # noqa: E402
from trainer.library.procs import alive  # noqa: E402

CLI = [sys.executable, "-m", "device.command_line"]


def _listing(folder: Path) -> dict[str, tuple[int, int]]:
    """Everything under the episode's state ``folder`` but what the sandbox lets the file
    manager write (the tree, its own HOME and runtime folder): path -> (size, mtime_ns)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        if Path(dirpath) == folder:
            dirnames[:] = [d for d in dirnames if d not in ("tree", "home", "run")]
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(folder))] = (st.st_size if not p.is_dir() else 0,
                                               st.st_mtime_ns if not p.is_dir() else 0)
    return out


def test_the_teacher_deletes_a_file_through_hid_and_the_disk_says_so() -> None:
    env = FilesEnv("delete-file")
    try:
        _, info = env.reset(seed=11)
        ep = env.host.episode
        target = env.host.tree / ep.targets["files"][0]
        assert target.is_file() and not env.host.done()
        ret, steps, info = play_files_episode(env, FilesTeacher(env), seed=11)
        assert ret == 1.0 and steps <= 6, (ret, steps, info)
        target = env.host.tree / env.host.episode.targets["files"][0]
        assert not target.exists()
        assert env.host.snapshot() == env.host.episode.expected
        assert env.host.sentinel_intact()
    finally:
        env.close()


def test_the_file_manager_cannot_write_outside_the_tree() -> None:
    env = FilesEnv("create-folder")
    teacher = FilesTeacher(env)
    try:
        env.reset(seed=12)
        state, tree = env.host.state, env.host.tree
        before = _listing(state)
        pid = env.host.manager.pid
        mounts = {ln.split()[4]: ln.split()[5].split(",")[0] for ln in
                  Path(f"/proc/{pid}/mountinfo").read_text().splitlines()}
        writable = sorted(m for m, opt in mounts.items() if opt == "rw"
                          and m not in ("/proc", "/dev") and not m.startswith("/dev/"))
        assert writable == sorted(map(str, (tree, state / "home", state / "run"))), mounts
        assert mounts["/"] == mounts["/tmp"] == mounts["/usr"] == mounts["/etc"] == "ro"
        # what the file manager sees: the system's files, not the user's, not the sentinel
        seen = Path(f"/proc/{pid}/root")
        assert (seen / "usr/bin/pcmanfm").is_file() and (seen / str(tree).lstrip("/")).is_dir()
        assert not (seen / str(state).lstrip("/") / "beside-the-tree.txt").exists()
        assert not (seen / Path.cwd().relative_to("/")).exists()
        assert not (seen / Path.home().relative_to("/")).exists() or Path.home() == Path("/")

        # Go > Parent Folder: the window shows the state folder, outside the tree ...
        for _ in range(4):
            lay = env.host.layout()
            if lay["location"].rstrip("/") == str(state):
                break
            move, _ = teacher._menu(lay, "Go", "Parent Folder")
            env.step(teacher.action(move))
        assert env.host.layout()["location"].rstrip("/") == str(state)
        # ... and File > Create New... > Folder, Enter there: refused by the sandbox
        for _ in range(6):
            lay = env.host.layout()
            if lay.get("dialog"):
                break
            move, _ = teacher._menu(lay, "File", "Folder", ("Create New...",))
            env.step(teacher.action(move))
        assert env.host.layout().get("dialog")
        x, y = env.cursor()
        env.step(teacher.action(Move(x, y, click=False, key="<Enter>")))
        assert not (state / "New").exists()

        # random clicks and keys, Ctrl held or not, anywhere on the screen
        rng = np.random.default_rng(0)
        for _ in range(8):
            env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        assert _listing(state) == before
        assert env.host.sentinel_intact()
        assert not (state / "New").exists()
    finally:
        env.close()


def test_a_file_task_end_to_end_through_the_device(tmp_path: Path) -> None:
    env = FilesEnv("delete-file")
    teacher = FilesTeacher(env)
    try:
        with TeacherServer(TeacherHandler(teacher)) as server:
            cfg = write_device_config(env, server.port, tmp_path / "device.toml")
            won, decisions, wall = play_files_device(env, teacher, cfg, seed=13, decisions=6)
        assert won, (decisions, env.host.layout())
        assert decisions == len(wall) <= 6
        assert not (env.host.tree / env.host.episode.targets["files"][0]).exists()
        assert env.host.snapshot() == env.host.episode.expected
        assert env.host.sentinel_intact()
    finally:
        env.close()


def test_run_prints_ready_and_leaves_nothing_behind() -> None:
    proc = subprocess.Popen([*CLI, "fileshost", "run", "--task", "open-folder", "--seed", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["event"] == "ready" and ready["instruction"].startswith("Open the folder")
        assert Path(ready["tree"]).is_dir() and set(ready["hid"]) >= {"abs-mouse", "keyboard"}
        pids = ready["pids"]
        assert len(pids) >= 4  # Xvfb, the bus, the sandbox and PCManFM, the AT-SPI probe
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert '"stopped"' in out
    assert not [p for p in pids if alive(p)]
    assert not Path(ready["tree"]).exists()
