"""FilesEnv's tasks: an instruction, the tree expected after it, and what the window must show.

Each task is drawn from the episode's tree (:class:`~trainer.hosts.fileshost.tree.TreeSpec`)
and a seed. Success is read from the filesystem itself: the tree after the episode, read back
with :func:`~trainer.hosts.fileshost.tree.snapshot`, must equal the expected tree exactly
(nothing else created, changed or removed); the open-folder and selection tasks also need the
window's state, read over AT-SPI (the location bar's folder, the selected rows).

| task | instruction (example) | needs typing |
|---|---|---|
| ``select-file`` | Select the file budget.txt | no |
| ``select-type`` | Select every PDF file (.pdf) | yes (Ctrl+click) |
| ``open-folder`` | Open the folder photos | no |
| ``delete-file`` | Delete the file agenda.csv | no |
| ``copy-file`` | Copy the file memo.png into the folder music | no |
| ``move-file`` | Move the file memo.png into the folder music | no |
| ``move-type`` | Move every text file (.txt) into the folder drafts | yes (Ctrl+click) |
| ``rename-file`` | Rename the file todo.txt to plan.txt | yes |
| ``create-folder`` | Create a folder named inbox | yes |
| ``make-and-move`` | Create a folder named inbox and move todo.txt into it | yes |

``needs typing`` tasks need the keyboard, ``FilesEnv(text=True)`` (names typed, Ctrl held for
a multiple selection); the others are played with pointer clicks alone (the menus), so a
device with the absolute-pointer sink plays them.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from trainer.hosts.fileshost.tree import FILE_TYPES, Snapshot, TreeSpec, spec_snapshot

NEW_NAMES = ("inbox", "keep", "old", "shared", "spare", "later", "misc", "final")
RENAME_STEMS = ("plan", "draft", "copy", "final", "notes2", "v2", "latest", "new")


@dataclass(frozen=True)
class Episode:
    """One task on one tree: the instruction, the expected tree, the window's goal."""

    task: str
    instruction: str
    expected: Snapshot
    location: str | None = None  # the folder (relative, "" = the root) the window must show
    selected: frozenset[str] | None = None  # the names that must be selected, exactly
    words: tuple[str, ...] = ()  # the names the instruction gives, in order (to type)
    targets: Mapping[str, Any] = field(default_factory=dict)  # for the teacher

    def check(self, tree: Snapshot, window: Mapping[str, Any] | None,
              root_location: str) -> bool:
        """Whether the task is done: ``tree`` (the snapshot now) is the expected tree and,
        where the task says, ``window`` (a layout) shows the folder / selection."""
        if tree != self.expected:
            return False
        if self.location is None and self.selected is None:
            return True
        if window is None or window.get("error") or window.get("dialog"):
            return False
        if self.location is not None:
            want = root_location.rstrip("/") + ("/" + self.location if self.location else "")
            if window.get("location", "").rstrip("/") != want:
                return False
        if self.selected is not None:
            if window.get("location", "").rstrip("/") != root_location.rstrip("/"):
                return False
            chosen = frozenset(r["name"] for r in window.get("rows", []) if r["selected"])
            if chosen != self.selected:
                return False
        return True


def _moved(snap: Snapshot, src: str, dst: str) -> Snapshot:
    out = dict(snap)
    out[dst] = out.pop(src)
    return out


def _type_group(spec: TreeSpec, rng: random.Random) -> tuple[str, list[str]]:
    """An extension with at least two files in the root, and those files."""
    by_ext: dict[str, list[str]] = {}
    for name in spec.top_files():
        by_ext.setdefault(name.rsplit(".", 1)[1], []).append(name)
    groups = sorted(ext for ext, names in by_ext.items() if len(names) >= 2)
    ext = rng.choice(groups)
    return ext, by_ext[ext]


def _select_file(spec: TreeSpec, rng: random.Random) -> Episode:
    name = rng.choice(spec.top_files())
    return Episode("select-file", f"Select the file {name}", spec_snapshot(spec), None,
                   frozenset({name}), (name,), {"files": [name]})


def _select_type(spec: TreeSpec, rng: random.Random) -> Episode:
    ext, names = _type_group(spec, rng)
    return Episode("select-type", f"Select every {FILE_TYPES[ext]} file (.{ext})",
                   spec_snapshot(spec), None, frozenset(names), (), {"files": names})


def _open_folder(spec: TreeSpec, rng: random.Random) -> Episode:
    name = rng.choice(spec.top_folders())
    return Episode("open-folder", f"Open the folder {name}", spec_snapshot(spec), name, None,
                   (name,), {"folder": name})


def _delete_file(spec: TreeSpec, rng: random.Random) -> Episode:
    name = rng.choice(spec.top_files())
    snap = spec_snapshot(spec)
    del snap[name]
    return Episode("delete-file", f"Delete the file {name}", snap, words=(name,),
                   targets={"files": [name]})


def _copy_or_move(spec: TreeSpec, rng: random.Random, move: bool) -> Episode:
    name = rng.choice(spec.top_files())
    folder = rng.choice(spec.top_folders())
    snap = spec_snapshot(spec)
    if move:
        snap = _moved(snap, name, f"{folder}/{name}")
    else:
        snap[f"{folder}/{name}"] = snap[name]
    verb = "Move" if move else "Copy"
    return Episode("move-file" if move else "copy-file",
                   f"{verb} the file {name} into the folder {folder}", snap,
                   words=(name, folder), targets={"files": [name], "folder": folder})


def _move_type(spec: TreeSpec, rng: random.Random) -> Episode:
    ext, names = _type_group(spec, rng)
    folder = rng.choice(spec.top_folders())
    snap = spec_snapshot(spec)
    for name in names:
        snap = _moved(snap, name, f"{folder}/{name}")
    return Episode("move-type", f"Move every {FILE_TYPES[ext]} file (.{ext}) into the folder "
                   f"{folder}", snap, words=(folder,), targets={"files": names,
                                                                "folder": folder})


def _free_name(spec: TreeSpec, rng: random.Random, pool: tuple[str, ...]) -> str:
    taken = {p.rsplit("/", 1)[-1] for p in (*spec.folders, *(f for f, _ in spec.files))}
    return rng.choice([n for n in pool if n not in taken])


def _rename_file(spec: TreeSpec, rng: random.Random) -> Episode:
    name = rng.choice(spec.top_files())
    ext = name.rsplit(".", 1)[1]
    new = f"{_free_name(spec, rng, RENAME_STEMS)}.{ext}"
    snap = _moved(spec_snapshot(spec), name, new)
    return Episode("rename-file", f"Rename the file {name} to {new}", snap, words=(name, new),
                   targets={"files": [name], "new": new})


def _create_folder(spec: TreeSpec, rng: random.Random) -> Episode:
    new = _free_name(spec, rng, NEW_NAMES)
    snap = spec_snapshot(spec)
    snap[new] = ("dir", "")
    return Episode("create-folder", f"Create a folder named {new}", snap, words=(new,),
                   targets={"new": new})


def _make_and_move(spec: TreeSpec, rng: random.Random) -> Episode:
    new = _free_name(spec, rng, NEW_NAMES)
    name = rng.choice(spec.top_files())
    snap = spec_snapshot(spec)
    snap[new] = ("dir", "")
    snap = _moved(snap, name, f"{new}/{name}")
    return Episode("make-and-move", f"Create a folder named {new} and move {name} into it",
                   snap, words=(new, name), targets={"files": [name], "folder": new,
                                                     "new": new})


TASKS: dict[str, Callable[[TreeSpec, random.Random], Episode]] = {
    "select-file": _select_file,
    "select-type": _select_type,
    "open-folder": _open_folder,
    "delete-file": _delete_file,
    "copy-file": lambda s, r: _copy_or_move(s, r, move=False),
    "move-file": lambda s, r: _copy_or_move(s, r, move=True),
    "move-type": _move_type,
    "rename-file": _rename_file,
    "create-folder": _create_folder,
    "make-and-move": _make_and_move,
}
#: tasks that need typing (the keyboard); the rest are played with pointer clicks alone
TEXT_TASKS = frozenset({"select-type", "move-type", "rename-file", "create-folder",
                        "make-and-move"})
#: the five pointer-only tasks the device bench plays
DEVICE_TASKS = ("select-file", "open-folder", "delete-file", "copy-file", "move-file")


def check_file_task(task: str) -> str:
    """``task`` if FilesEnv has it; ValueError naming the tasks otherwise."""
    if task not in TASKS:
        raise ValueError(f"task = {task!r}: FilesEnv has no such task (one of "
                         f"{', '.join(TASKS)})")
    return task


def make_episode(task: str, spec: TreeSpec, seed: int) -> Episode:
    """The episode of ``task`` on the tree ``spec``, drawn with ``seed``."""
    return TASKS[check_file_task(task)](spec, random.Random(seed * 7919 + 17))
