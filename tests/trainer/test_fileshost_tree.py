"""FilesEnv's scratch trees and task checks, on the real filesystem (no X needed)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from trainer.hosts.fileshost.tasks import TASKS, make_episode
from trainer.hosts.fileshost.tree import (
    FIXED_MTIME,
    TreeSpec,
    build_tree,
    check_relative,
    inside,
    make_spec,
    snapshot,
    spec_snapshot,
)


def test_a_seed_gives_one_tree_with_unique_names_and_a_type_group() -> None:
    assert make_spec(7) == make_spec(7)
    assert make_spec(7) != make_spec(8)
    for seed in range(50):
        spec = make_spec(seed)
        names = [p.rsplit("/", 1)[-1] for p in (*spec.folders, *(f for f, _ in spec.files))]
        assert len(names) == len(set(names)), names
        exts = [n.rsplit(".", 1)[1] for n in spec.top_files()]
        assert max(exts.count(e) for e in exts) >= 2
        assert 3 <= len(spec.top_folders()) <= 4 and 5 <= len(spec.top_files()) <= 7


def test_a_built_tree_reads_back_as_its_spec_with_fixed_times(tmp_path: Path) -> None:
    spec = make_spec(3)
    root = build_tree(tmp_path / "tree", spec)
    assert snapshot(root) == spec_snapshot(spec)
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            assert os.stat(Path(dirpath) / name).st_mtime == FIXED_MTIME
    with pytest.raises(ValueError, match="not empty"):
        build_tree(root, spec)


def test_symlinks_and_paths_out_of_the_tree_are_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.txt"
    outside.write_text("keep\n")
    root = build_tree(tmp_path / "tree", make_spec(4))
    with pytest.raises(ValueError, match="outside the tree"):
        inside(root, "../outside.txt")
    (root / "link").symlink_to(outside)
    with pytest.raises(ValueError, match="outside the tree"):
        inside(root, "link")  # resolved: the link leads out
    with pytest.raises(ValueError, match="'link' is a symlink"):
        snapshot(root)
    for bad in ("../x", "/etc/passwd", "a/../../x", ".hidden", "a//b", ""):
        with pytest.raises(ValueError, match="path = "):
            check_relative(bad)
    with pytest.raises(ValueError, match="path = '../escape'"):
        TreeSpec(folders=(), files=(("../escape", "x"),))
    link_root = tmp_path / "linked-root"
    link_root.symlink_to(tmp_path / "tree")
    with pytest.raises(ValueError, match="a symlink"):
        build_tree(link_root, make_spec(4))
    assert outside.read_text() == "keep\n"
    with pytest.raises(ValueError, match="seed = -1"):
        make_spec(-1)


def _do(root: Path, task: str, targets: dict) -> None:
    """The task done by hand on the real tree (what the file manager should leave)."""
    files, folder, new = targets.get("files", []), targets.get("folder"), targets.get("new")
    if task == "delete-file":
        (root / files[0]).unlink()
    elif task == "copy-file":
        shutil.copy2(root / files[0], root / folder / files[0])
    elif task in ("move-file", "move-type"):
        for f in files:
            os.rename(root / f, root / folder / f)
    elif task == "rename-file":
        os.rename(root / files[0], root / new)
    elif task == "create-folder":
        (root / new).mkdir()
    elif task == "make-and-move":
        (root / new).mkdir()
        os.rename(root / files[0], root / new / files[0])


@pytest.mark.parametrize("task", sorted(TASKS))
def test_success_is_read_from_the_filesystem(tmp_path: Path, task: str) -> None:
    spec = make_spec(21)
    root = build_tree(tmp_path / "tree", spec)
    ep = make_episode(task, spec, 21)
    loc = str(root)
    window = {"location": loc, "rows": [], "dialog": None}
    if ep.location is not None:
        window["location"] = f"{loc}/{ep.location}"
    if ep.selected is not None:
        window["rows"] = [{"name": n, "selected": True} for n in ep.selected]
    changes = ep.expected != spec_snapshot(spec)
    # before: done only for the tasks that change nothing on disk
    assert ep.check(snapshot(root), window, loc) is not changes
    _do(root, task, dict(ep.targets))
    assert ep.check(snapshot(root), window, loc)
    # one more change anywhere in the tree (a stray file) and it is not done
    (root / spec.top_folders()[0] / "stray.txt").write_text("x")
    assert not ep.check(snapshot(root), window, loc)
    (root / spec.top_folders()[0] / "stray.txt").unlink()
    if ep.location is not None or ep.selected is not None:
        assert not ep.check(snapshot(root), {"location": "/elsewhere", "rows": [],
                                             "dialog": None}, loc)


def test_an_unknown_task_names_the_tasks() -> None:
    with pytest.raises(ValueError, match="task = 'copy'.*select-file"):
        make_episode("copy", make_spec(1), 1)
