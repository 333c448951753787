"""The file manager's accessible layout, read over AT-SPI; run by Debian's own Python.

Not imported by the project: ``python3-pyatspi`` is built for the system interpreter
(``/usr/bin/python3``, with its ``gi``), so :class:`trainer.hosts.fileshost.layout.
LayoutReader` runs this file as a child process and talks to it in JSON lines. Each line on
stdin is a request ``{"pid": N}``; the answer is one JSON line with the window of process N:

- ``title``: the frame's name (PCManFM: the open folder's name);
- ``location``: the text of the location bar (the open folder's path);
- ``rows``: the list view's rows, top to bottom: ``name``, ``bbox`` [x, y, w, h] of the
  name cell on the screen, ``selected``;
- ``menus``: the menu bar's items (``name``, ``bbox``);
- ``items``: the menu items on screen now (an open menu's), ``name``, ``bbox``,
  ``enabled``;
- ``dialog``: a dialog window of the process (``title``, ``bbox``, ``text`` of its entry,
  ``buttons``), or null;
- ``error``: set instead when the process has no window yet.

Names only, no imports of the project: the file stands alone.
"""

from __future__ import annotations

import json
import sys

import pyatspi  # type: ignore[import-not-found]

NOWHERE = -2**31


def _bbox(node):
    try:
        e = node.queryComponent().getExtents(pyatspi.DESKTOP_COORDS)
    except Exception:  # noqa: BLE001 - not a component
        return None
    if e.x == NOWHERE or e.y == NOWHERE or e.width <= 1 or e.height <= 1:
        return None
    return [e.x, e.y, e.width, e.height]


def _role(node):
    try:
        return node.getRoleName()
    except Exception:  # noqa: BLE001 - gone while being read
        return ""


def _children(node):
    try:
        return [c for c in node if c is not None]
    except Exception:  # noqa: BLE001
        return []


def _walk(node, want, out, depth=0, skip=()):
    role = _role(node)
    if role in want:
        out.setdefault(role, []).append(node)
        if role in ("table", "menu bar"):
            return
    if role in skip or depth > 40:
        return
    for child in _children(node):
        _walk(child, want, out, depth + 1, skip)


def _file_table(tables):
    """The list view on screen: a folder opened in the same tab gets a new view, and the old
    one stays in the tree without the showing state."""
    for t in tables:
        heads = [c.name for c in _children(t) if _role(c) == "table column header"]
        try:
            showing = t.getState().contains(pyatspi.STATE_SHOWING)
        except Exception:  # noqa: BLE001
            showing = False
        if "Name" in heads and showing:
            return t, heads
    return None, []


def _rows(table, heads):
    """Rows of GTK2's tree view: per row, a cell per column (the first a parent cell holding
    the icon and the name)."""
    cells = [c for c in _children(table) if _role(c) == "table cell"]
    ncol = len(heads)
    rows = []
    for i in range(0, len(cells) - ncol + 1, ncol):
        first = cells[i]
        name_cell = first
        for sub in _children(first):
            if sub.name:
                name_cell = sub
        name = name_cell.name
        try:
            selected = first.getState().contains(pyatspi.STATE_SELECTED)
        except Exception:  # noqa: BLE001
            selected = False
        rows.append({"name": name, "bbox": _bbox(name_cell) or _bbox(first),
                     "selected": bool(selected)})
    return rows


def _menu_items(menu, out):
    for item in _children(menu):
        role = _role(item)
        box = _bbox(item)
        try:  # GTK2's gail marks an open menu's items visible and gives them extents
            state = item.getState()
            visible = state.contains(pyatspi.STATE_VISIBLE)
            enabled = state.contains(pyatspi.STATE_SENSITIVE)
        except Exception:  # noqa: BLE001
            visible = enabled = False
        if role in ("menu item", "menu", "check menu item", "radio menu item") and box \
                and visible and item.name:
            out.append({"name": item.name, "bbox": box, "enabled": bool(enabled)})
        if role == "menu":
            _menu_items(item, out)


def layout(pid):
    desktop = pyatspi.Registry.getDesktop(0)
    app = None
    for a in _children(desktop):
        try:
            if a.get_process_id() == pid:
                app = a
                break
        except Exception:  # noqa: BLE001
            continue
    if app is None:
        return {"error": f"process {pid} has no accessible application yet"}
    try:
        app.clear_cache()
    except Exception:  # noqa: BLE001
        pass
    frames = [w for w in _children(app) if _role(w) == "frame"]
    dialogs = [w for w in _children(app) if _role(w) in ("dialog", "alert")]
    if not frames:
        return {"error": f"process {pid} has no window yet"}
    frame = frames[0]
    found = {}
    _walk(frame, ("table", "menu bar", "text"), found, skip=("menu",))
    table, heads = _file_table(found.get("table", []))
    location = ""
    for t in found.get("text", []):
        try:
            text = t.queryText().getText(0, -1)
        except Exception:  # noqa: BLE001
            continue
        if text.startswith("/"):
            location = text
            break
    menus, items = [], []
    for bar in found.get("menu bar", []):
        for m in _children(bar):
            box = _bbox(m)
            if box and m.name:
                menus.append({"name": m.name, "bbox": box})
            _menu_items(m, items)
    dialog = None
    for d in dialogs:
        box = _bbox(d)
        if box is None:
            continue
        parts = {}
        _walk(d, ("text", "push button"), parts)
        entry = ""
        for t in parts.get("text", []):
            try:
                entry = t.queryText().getText(0, -1)
                break
            except Exception:  # noqa: BLE001
                continue
        buttons = [{"name": b.name, "bbox": _bbox(b)} for b in parts.get("push button", [])
                   if b.name and _bbox(b)]
        dialog = {"title": d.name, "bbox": box, "text": entry, "buttons": buttons}
    return {"title": frame.name, "location": location,
            "rows": _rows(table, heads) if table is not None else [],
            "menus": menus, "items": items, "dialog": dialog}


def main():
    for line in sys.stdin:
        try:
            req = json.loads(line)
            out = layout(int(req["pid"]))
        except Exception as exc:  # noqa: BLE001 - answered, the reader decides
            out = {"error": f"{type(exc).__name__}: {exc}"}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
