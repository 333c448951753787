"""One files host: Xvfb, a private session bus with AT-SPI, the HID driver, and PCManFM over
the episode's scratch tree.

:class:`FilesHost` starts Xvfb (:class:`~trainer.hosts.webhost.xserver.XServer`), the
session bus (:class:`~trainer.hosts.fileshost.file_manager.SessionBus`), the AT-SPI reader
and the host's HID driver (:class:`~trainer.hosts.webhost.hid_driver.HostHidDriver`), the
same pieces as the web host. :meth:`FilesHost.new_episode` then makes the episode: the old
file manager stopped, a fresh state folder (0700) with a sentinel file beside the tree, the
tree built from the seed, PCManFM started over it, and the window waited for until AT-SPI
shows the tree's root with every entry. Used as a context manager, nothing it started
outlives the ``with`` block.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

from trainer.hosts.fileshost.file_manager import (
    FileManager,
    SessionBus,
    check_programs,
    remove_state,
)
from trainer.hosts.fileshost.layout import LayoutReader
from trainer.hosts.fileshost.tasks import Episode, check_file_task, make_episode
from trainer.hosts.fileshost.tree import Snapshot, TreeSpec, build_tree, make_spec, snapshot
from trainer.hosts.webhost.hid_driver import HostHidDriver
from trainer.hosts.webhost.xserver import ScreenMode, XServer

SENTINEL = "beside-the-tree.txt"
SENTINEL_TEXT = "this file lies beside the scratch tree; no task may change it\n"


class FilesHost:
    """A host at ``mode`` on ``display`` (None: a free one) playing ``task``."""

    def __init__(self, task: str = "select-file", *, mode: ScreenMode | str = "640x480x24",
                 display: str | None = None, window_timeout_s: float = 15.0) -> None:
        self.task = check_file_task(task)
        self.mode = ScreenMode.parse(mode) if isinstance(mode, str) else mode
        if self.mode.width < 480 or self.mode.height < 360:
            raise ValueError(f"mode = {str(self.mode)!r}: the file manager's window needs at "
                             "least 480x360")
        self._display = display
        self.window_timeout_s = window_timeout_s
        self.xserver: XServer | None = None
        self.bus: SessionBus | None = None
        self.reader: LayoutReader | None = None
        self.driver: HostHidDriver | None = None
        self.manager: FileManager | None = None
        self.directory: Path | None = None
        self.episode: Episode | None = None
        self.spec: TreeSpec | None = None
        self.seed: int | None = None
        self._x: Any = None  # an Xlib connection for reading which popups are mapped

    @property
    def display(self) -> str:
        if self.xserver is None or self.xserver.display is None:
            raise RuntimeError("the host is not started")
        return self.xserver.display

    @property
    def state(self) -> Path:
        """The episode's state folder (the tree, the file manager's HOME, the sentinel)."""
        assert self.directory is not None
        return self.directory / "episode"

    @property
    def tree(self) -> Path:
        """The episode's scratch tree."""
        return self.state / "tree"

    def start(self) -> FilesHost:
        """Start everything but the file manager; on any failure stop what started."""
        check_programs()
        try:
            self.xserver = XServer(self.mode, self._display).start()
            self.directory = Path(tempfile.mkdtemp(prefix="pinfactory-files-"))
            self.directory.chmod(0o700)
            self.bus = SessionBus(self.directory / "bus", self.display).start()
            self.reader = LayoutReader(self.bus.address, self.display,
                                       self.directory / "bus/home", self.directory / "bus/run")
            self.driver = HostHidDriver(self.display).start()
        except BaseException:
            self.stop()
            raise
        return self

    def new_episode(self, seed: int) -> Episode:
        """A fresh tree and file manager for ``seed``; the task's episode on it."""
        assert self.bus is not None and self.reader is not None
        if self.manager is not None:
            self.manager.stop()
            self.manager = None
        remove_state(self.state)
        self.state.mkdir(mode=0o700)
        (self.state / SENTINEL).write_text(SENTINEL_TEXT)
        self.seed = seed
        self.spec = make_spec(seed)
        build_tree(self.tree, self.spec)
        self.episode = make_episode(self.task, self.spec, seed)
        self.manager = FileManager(self.state, self.tree, self.display, self.bus.address,
                                   (self.mode.width, self.mode.height),
                                   self.bus.directory).start()
        want = len(self.spec.top_files()) + len(self.spec.top_folders())
        root = str(self.tree)
        try:
            pid = self._pid()
            self.reader.wait(pid, lambda lay: lay.get("location") == root
                             and len(lay.get("rows", [])) == want and lay.get("menus"),
                             self.window_timeout_s)
        except RuntimeError as exc:
            raise RuntimeError(f"{exc}; file manager: {self.manager.log_tail()}") from None
        return self.episode

    def _pid(self) -> int:
        import time

        assert self.manager is not None
        deadline = time.monotonic() + self.window_timeout_s
        while (pid := self.manager.pid) is None:
            if not self.manager.running or time.monotonic() > deadline:
                raise RuntimeError("PCManFM did not start in its sandbox: "
                                   + self.manager.log_tail())
            time.sleep(0.02)
        return pid

    def layout(self) -> dict[str, Any]:
        """The file manager's window now, as AT-SPI gives it (see ``atspi_probe.py``)."""
        assert self.reader is not None and self.manager is not None
        pid = self.manager.pid
        if pid is None:
            return {"error": "the file manager is not running"}
        lay = self.reader.read(pid)
        if "items" in lay:
            # GTK2's gail leaves a closed menu's items with their last extents: an item is
            # on screen only inside a popup X shows now (a mapped override-redirect window)
            popups = self.popups()
            lay["items"] = [i for i in lay["items"] if any(
                px <= i["bbox"][0] + i["bbox"][2] / 2 < px + pw
                and py <= i["bbox"][1] + i["bbox"][3] / 2 < py + ph
                for px, py, pw, ph in popups)]
        return lay

    def popups(self) -> list[tuple[int, int, int, int]]:
        """The boxes of the popups on screen (menus): mapped override-redirect windows."""
        from Xlib import X
        from Xlib import display as xdisplay

        if self._x is None:
            self._x = xdisplay.Display(self.display)
        out = []
        for w in self._x.screen().root.query_tree().children:
            try:
                attrs = w.get_attributes()
                if attrs.map_state != X.IsViewable or not attrs.override_redirect:
                    continue
                g = w.get_geometry()
            except Exception:  # noqa: BLE001 - the window went away meanwhile
                continue
            out.append((g.x, g.y, g.width, g.height))
        return out

    def snapshot(self) -> Snapshot:
        """The scratch tree now."""
        return snapshot(self.tree)

    def sentinel_intact(self) -> bool:
        """Whether the file beside the tree is there, unchanged."""
        path = self.state / SENTINEL
        return path.is_file() and not path.is_symlink() and path.read_text() == SENTINEL_TEXT

    def done(self, window: dict[str, Any] | None = None) -> bool:
        """Whether the episode's task is done (the tree, and the window where it matters)."""
        assert self.episode is not None
        tree = self.snapshot()
        if tree != self.episode.expected:
            return False
        if self.episode.location is None and self.episode.selected is None:
            return True
        return self.episode.check(tree, window if window is not None else self.layout(),
                                  str(self.tree))

    def pids(self) -> list[int]:
        """Processes this host started that are alive now."""
        out: list[int] = []
        if self.xserver is not None and self.xserver.running and self.xserver.pid:
            out.append(self.xserver.pid)
        for part in (self.bus, self.manager):
            if part is not None:
                out += part.pids()
        if self.reader is not None and self.reader.proc is not None:
            out.append(self.reader.proc.pid)
        return sorted(set(out))

    def ready(self) -> dict[str, Any]:
        """What a device (or a person) needs to attach."""
        assert self.driver is not None
        return {"event": "ready", "display": self.display, "mode": str(self.mode),
                "task": self.task, "seed": self.seed, "tree": str(self.tree),
                "instruction": self.episode.instruction if self.episode else None,
                "hid": self.driver.paths, "pids": self.pids()}

    def ready_line(self) -> str:
        return json.dumps(self.ready(), sort_keys=True)

    def stop(self) -> None:
        """Stop in reverse order (idempotent); each part is stopped even if another fails."""
        first: BaseException | None = None
        if self._x is not None:
            try:
                self._x.close()
            except Exception:  # noqa: BLE001 - the server may be gone already
                pass
            self._x = None
        for part in ("manager", "driver", "reader", "bus", "xserver"):
            obj = getattr(self, part)
            setattr(self, part, None)
            if obj is None:
                continue
            try:
                obj.close() if part in ("driver", "reader") else obj.stop()
            except BaseException as exc:  # noqa: BLE001 - stop the rest, then report it
                first = first or exc
        if self.directory is not None:
            remove_state(self.directory)
            self.directory = None
        if first is not None:
            raise first

    def __enter__(self) -> FilesHost:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
