"""The scratch folder tree of an episode: made from a seed, read back, and kept confined.

:func:`make_spec` draws a small tree from a seed: three to four folders (one of them with a
subfolder) and five to seven files of a few types, every name unique in the whole tree, so a
task that names a file or folder names exactly one. :func:`build_tree` writes it under a
fresh root with fixed contents and one fixed modification time (the file manager's list then
looks the same on every run of a seed). :func:`snapshot` reads a tree back as
``{relative path: ("dir", "") | ("file", sha256)}``, the form every task's expected tree takes.

Confinement: every path is resolved and must lie inside the root (:func:`inside`), a symlink
anywhere in a tree is refused when building and when reading it back, and a name with a
separator, ``..`` or a leading dot is refused in a spec.
"""

from __future__ import annotations

import hashlib
import os
import random
import stat
from dataclasses import dataclass
from pathlib import Path

FOLDER_NAMES = ("archive", "drafts", "music", "photos", "projects", "reports", "backup",
                "invoices", "notes", "travel", "recipes", "letters")
FILE_STEMS = ("budget", "summary", "holiday", "minutes", "agenda", "poster", "invoice",
              "contract", "diagram", "report", "schedule", "todo", "letter", "sketch",
              "results", "outline", "receipt", "menu", "roster", "memo")
#: extension -> what the instructions call the type
FILE_TYPES = {"txt": "text", "png": "image", "pdf": "PDF", "csv": "spreadsheet"}
FIXED_MTIME = 1_704_067_200  # 2024-01-01 00:00 UTC: the same "Modified" column every run
MAX_ENTRIES = 64


@dataclass(frozen=True)
class TreeSpec:
    """A tree: folders (relative paths, parents first) and files (relative path, content)."""

    folders: tuple[str, ...]
    files: tuple[tuple[str, str], ...]

    def __post_init__(self) -> None:
        names = [*self.folders, *(p for p, _ in self.files)]
        if len(names) > MAX_ENTRIES:
            raise ValueError(f"tree: {len(names)} entries, more than the limit {MAX_ENTRIES}")
        for rel in names:
            check_relative(rel)
        if len(set(names)) != len(names):
            raise ValueError("tree: a path is listed twice")

    def top_files(self) -> list[str]:
        """The files directly in the root, by name."""
        return sorted(p for p, _ in self.files if "/" not in p)

    def top_folders(self) -> list[str]:
        """The folders directly in the root, by name."""
        return sorted(p for p in self.folders if "/" not in p)


def check_relative(rel: str) -> str:
    """``rel`` if it is a plain relative path inside a tree; ValueError naming it otherwise."""
    parts = rel.split("/")
    if not rel or rel.startswith("/") or any(p in ("", ".", "..") or p.startswith(".")
                                             for p in parts):
        raise ValueError(f"path = {rel!r}: must be relative, without '.', '..', empty or "
                         "hidden parts")
    if any(len(p) > 64 for p in parts):
        raise ValueError(f"path = {rel!r}: a part is longer than 64 characters")
    return rel


def inside(root: Path, path: str | os.PathLike[str]) -> Path:
    """``root / path`` resolved; ValueError if it leads outside ``root`` (symlinks followed)."""
    base = Path(root).resolve()
    full = (base / path).resolve()
    if full != base and base not in full.parents:
        raise ValueError(f"path = {str(path)!r}: resolves to {full}, outside the tree {base}")
    return full


def make_spec(seed: int) -> TreeSpec:
    """A tree drawn from ``seed`` (the same tree for the same seed)."""
    if not 0 <= seed < 2**63:
        raise ValueError(f"seed = {seed}: out of range 0..2**63-1")
    rng = random.Random(seed)
    folders = rng.sample(FOLDER_NAMES, rng.randint(3, 4) + 1)
    sub = folders.pop()  # the subfolder's name, unique in the tree too
    parent = rng.choice(folders)
    stems = rng.sample(FILE_STEMS, 9)
    exts = list(FILE_TYPES)
    # at least two files of one type in the root (the select-by-type tasks need a group)
    group = rng.choice(exts)
    n_top = rng.randint(5, 7)
    top_exts = [group, group] + [rng.choice(exts) for _ in range(n_top - 2)]
    rng.shuffle(top_exts)
    files = [(f"{stems[i]}.{ext}", f"{stems[i]} {seed} {i}\n") for i, ext in enumerate(top_exts)]
    inner = rng.choice(folders)
    files.append((f"{inner}/{stems[n_top]}.{rng.choice(exts)}", f"inner {seed}\n"))
    files.append((f"{parent}/{sub}/{stems[n_top + 1]}.{rng.choice(exts)}", f"deep {seed}\n"))
    return TreeSpec(tuple([*sorted(folders), f"{parent}/{sub}"]), tuple(files))


def build_tree(root: Path, spec: TreeSpec) -> Path:
    """Write ``spec`` under ``root`` (which must not exist, or be an empty folder); the root."""
    root = Path(root)
    if root.is_symlink():
        raise ValueError(f"root = {str(root)!r}: a symlink; the tree's root must be a folder")
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"root = {str(root)!r}: not empty")
    root.mkdir(mode=0o755, parents=True, exist_ok=True)
    for rel in spec.folders:
        inside(root, rel).mkdir()
    for rel, content in spec.files:
        path = inside(root, rel)
        with open(path, "x", encoding="utf-8") as f:
            f.write(content)
    for dirpath, dirnames, filenames in os.walk(root, topdown=False):
        for name in [*filenames, *dirnames]:
            os.utime(Path(dirpath) / name, (FIXED_MTIME, FIXED_MTIME), follow_symlinks=False)
    os.utime(root, (FIXED_MTIME, FIXED_MTIME))
    return root


Snapshot = dict[str, tuple[str, str]]


def snapshot(root: Path) -> Snapshot:
    """Every entry under ``root``: relative path -> ("dir", "") or ("file", sha256 of it).

    A symlink, or anything but folders and regular files, is refused (ValueError naming it):
    nothing in a tree may lead out of it."""
    root = Path(root)
    out: Snapshot = {}
    stack = [root]
    while stack:
        folder = stack.pop()
        with os.scandir(folder) as it:
            for entry in it:
                rel = os.path.relpath(entry.path, root)
                mode = entry.stat(follow_symlinks=False).st_mode
                if stat.S_ISLNK(mode):
                    raise ValueError(f"tree: {rel!r} is a symlink; a tree holds only folders "
                                     "and files")
                if stat.S_ISDIR(mode):
                    out[rel] = ("dir", "")
                    stack.append(Path(entry.path))
                elif stat.S_ISREG(mode):
                    with open(entry.path, "rb") as f:
                        out[rel] = ("file", hashlib.sha256(f.read()).hexdigest())
                else:
                    raise ValueError(f"tree: {rel!r} is not a folder or a regular file")
                if len(out) > 10 * MAX_ENTRIES:
                    raise ValueError(f"tree: more than {10 * MAX_ENTRIES} entries")
    return out


def spec_snapshot(spec: TreeSpec) -> Snapshot:
    """What :func:`snapshot` reads back from a tree :func:`build_tree` made of ``spec``."""
    out: Snapshot = {rel: ("dir", "") for rel in spec.folders}
    for rel, content in spec.files:
        out[rel] = ("file", hashlib.sha256(content.encode()).hexdigest())
    return out
