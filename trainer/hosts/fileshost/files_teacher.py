"""The privileged files teacher: reads the tree and the window's accessible layout, acts only
through HID.

Each decision reads the episode (which files and folder the task names) and the window as
AT-SPI gives it (the open folder, the list's rows with their boxes and selection, the menu
bar, an open menu's items, a dialog), and answers with one :class:`Move`: a point to click
on the screen and, with the keyboard, one key or name to type. :meth:`FilesTeacher.act` makes
it an action of :class:`~trainer.hosts.fileshost.files_env.FilesEnv`'s own space, which the
environment turns into HID reports like any other action; the device's teacher handler
(:mod:`trainer.hosts.fileshost.device_play`) sends the same moves as the absolute pointer's
actions. The pointer-only tasks are played through the menu bar (Edit > Open, Cut, Copy,
Paste, Remove); the keyboard adds Ctrl+click for a multiple selection, File > Create New... >
Folder and Edit > Rename... with the name typed.

The plan is read again from the window every decision; only what the window cannot show is
remembered (whether the files were cut or copied, how far a dialog's name has been typed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer.hosts.fileshost.files_env import FilesEnv


@dataclass(frozen=True)
class Move:
    """One decision: click at (x, y) (screen pixels) if ``click``, then ``key`` (None: none;
    ``"<Ctrl>"`` holds Control over the click)."""

    x: float
    y: float
    click: bool = True
    key: str | None = None


def centre(bbox: list[int], dx: float | None = None) -> tuple[float, float]:
    """A point of a box: ``dx`` pixels from its left edge (default its centre), mid-height."""
    x, y, w, h = bbox
    return (x + (w / 2 if dx is None else min(dx, w - 1)), y + h / 2)


class FilesTeacher:
    """Plays a :class:`FilesEnv` from its tree and the window's AT-SPI layout."""

    def __init__(self, env: FilesEnv) -> None:
        self.env = env
        self.reset()

    def reset(self) -> None:
        """Forget the episode's progress (call after env.reset)."""
        self.clipboard = False  # the files are cut or copied
        self.typed: str | None = None  # the dialog's entry: None, "all" (selected), "typed"
        self.made = False  # the new folder exists (make-and-move)
        self.selecting: list[str] = []  # the files already Ctrl+clicked

    # -- reading the window ----------------------------------------------------------------

    @staticmethod
    def _row(layout: dict[str, Any], name: str) -> dict[str, Any] | None:
        return next((r for r in layout.get("rows", []) if r["name"] == name), None)

    @staticmethod
    def _item(layout: dict[str, Any], name: str) -> dict[str, Any] | None:
        return next((i for i in layout.get("items", []) if i["name"] == name), None)

    def _menu(self, layout: dict[str, Any], menu: str, item: str,
              path: tuple[str, ...] = ()) -> tuple[Move, bool]:
        """The move that opens ``menu`` (then the submenus ``path``) and clicks ``item``;
        whether this move is the click on ``item`` itself."""
        found = self._item(layout, item)
        if found is not None and found.get("enabled", True):
            return Move(*centre(found["bbox"], 40)), True
        for sub in path:
            opened = self._item(layout, sub)
            if opened is not None and found is None:
                return Move(*centre(opened["bbox"], 40)), False
        title = next((m for m in layout.get("menus", []) if m["name"] == menu), None)
        if title is None:
            raise RuntimeError(f"the window has no {menu!r} menu: {layout.get('menus')}")
        return Move(*centre(title["bbox"])), False

    @staticmethod
    def _chosen(layout: dict[str, Any]) -> set[str]:
        return {r["name"] for r in layout.get("rows", []) if r["selected"]}

    def _select_all(self, layout: dict[str, Any], names: list[str]) -> Move | None:
        """The click (Ctrl+click after the first) towards exactly ``names`` selected; None
        once they are and no menu is open. With a menu open, the click closes it."""
        chosen = self._chosen(layout)
        if chosen == set(names) and not layout.get("items"):
            return None
        for name in names:
            if self._row(layout, name) is None:
                raise RuntimeError(f"no row {name!r} in {layout.get('location')}")
        if layout.get("items") or not chosen & set(names) or chosen - set(names) \
                or len(names) == 1:
            return Move(*centre(self._row(layout, names[0])["bbox"], 30))
        missing = next(n for n in names if n not in chosen)
        return Move(*centre(self._row(layout, missing)["bbox"], 30), key="<Ctrl>")

    def _on_selected(self, layout: dict[str, Any], names: list[str], menu: str, item: str
                     ) -> tuple[Move, bool]:
        """Select exactly ``names``, then ``menu`` > ``item``; (move, whether it clicks the
        item)."""
        if self._chosen(layout) != set(names):
            pick = self._select_all(layout, names)
            assert pick is not None
            return pick, False
        return self._menu(layout, menu, item)

    def _open(self, layout: dict[str, Any], folder: str) -> Move:
        return self._on_selected(layout, [folder], "Edit", "Open")[0]

    def _dialog_name(self, layout: dict[str, Any], name: str) -> Move:
        """Replace the open dialog's name with ``name`` and confirm it."""
        dialog = layout["dialog"]
        x, y = centre(dialog["bbox"])
        if dialog.get("text") == name:
            self.typed = None
            return Move(x, y, click=False, key="<Enter>")
        if self.typed == "all":  # the entry's text is selected: typing replaces it
            self.typed = "typed"
            return Move(x, y, click=False, key=name)
        self.typed = "all"  # first, or the typed name did not take: select all again
        return Move(x, y, click=False, key="<Ctrl+A>")

    # -- the plan --------------------------------------------------------------------------

    def decide(self, layout: dict[str, Any] | None = None) -> Move:
        """The next move for the episode, from the window's layout (read now if not given)."""
        env, host = self.env, self.env.host
        ep = host.episode
        assert ep is not None
        lay = layout if layout is not None else host.layout()
        if lay.get("error"):
            w, h = env.screen
            return Move(w / 2, h / 2, click=False)
        root = str(host.tree)
        here = lay.get("location", "").rstrip("/")
        files = list(ep.targets.get("files", []))
        folder = ep.targets.get("folder")
        task = ep.task
        if lay.get("dialog"):
            return self._dialog_name(lay, ep.targets["new"])
        if task == "select-file" or task == "select-type":
            return self._select_all(lay, files) or self._idle(lay)
        if task == "open-folder":
            if here == f"{root}/{folder}":
                return self._idle(lay)
            return self._open(lay, folder)
        if task == "delete-file":
            if self._row(lay, files[0]) is None:
                return self._idle(lay)
            return self._on_selected(lay, files, "Edit", "Remove")[0]
        if task == "rename-file":
            if self._row(lay, files[0]) is None:
                return self._idle(lay)
            return self._on_selected(lay, files, "Edit", "Rename...")[0]
        if task in ("create-folder", "make-and-move") and not self.made:
            if self._row(lay, ep.targets["new"]) is not None and here == root:
                self.made = True
            else:
                return self._menu(lay, "File", "Folder", ("Create New...",))[0]
        if task == "create-folder":
            return self._idle(lay)
        # copy-file, move-file, move-type, make-and-move: select, cut/copy, open, paste
        if here == root:
            if not self.clipboard:
                move, clicked = self._on_selected(lay, files, "Edit",
                                                  "Copy" if task == "copy-file" else "Cut")
                self.clipboard = clicked
                return move
            return self._open(lay, folder)
        if here == f"{root}/{folder}":
            if all(self._row(lay, f) is not None for f in files):
                return self._idle(lay)
            return self._menu(lay, "Edit", "Paste")[0]
        return self._idle(lay)

    def _idle(self, layout: dict[str, Any]) -> Move:
        """Nothing to do: stay where the pointer is, no click."""
        x, y = self.env.cursor()
        return Move(x, y, click=False)

    def act(self, layout: dict[str, Any] | None = None) -> np.ndarray:
        """The next move as an action of the env's action space."""
        return self.action(self.decide(layout))

    def action(self, move: Move) -> np.ndarray:
        """``move`` as an action of the env's action space (ValueError for a key the env
        cannot send)."""
        x, y = self.env.pointer_value(move.x, move.y)
        a = [x, y, 1.0 if move.click else -1.0]
        if self.env.text:
            a.append(self.env.key_value(move.key))
        elif move.key is not None:
            raise ValueError(f"key = {move.key!r}: the env has no keyboard (text=False)")
        return np.array(a, dtype=np.float32)


def play_files_episode(env: FilesEnv, teacher: FilesTeacher, seed: int | None = None
                 ) -> tuple[float, int, dict[str, Any]]:
    """One episode; (return, steps, last info)."""
    _, info = env.reset(seed=seed)
    teacher.reset()
    total, steps = 0.0, 0
    while True:
        _, reward, terminated, truncated, info = env.step(teacher.act())
        total += reward
        steps += 1
        if terminated or truncated:
            return total, steps, info
