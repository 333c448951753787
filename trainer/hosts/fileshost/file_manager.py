"""PCManFM on the host's X display, confined to the episode's scratch tree.

:class:`SessionBus` is the host's private D-Bus session bus: a ``dbus-daemon`` whose only
activatable service is the accessibility bus (``org.a11y.Bus``, AT-SPI), run with a private
HOME, so nothing it starts (no gvfs, no keyring) reads or writes the user's files.

:class:`FileManager` is one PCManFM process over one episode's folder: the state folder
(0700) holds the file manager's private HOME and XDG folders, its config and the tree. The
config fixes the view (the detailed list view sorted by name, folders first, a fixed window
size at (0, 0), no side pane, no thumbnails, no trash: delete removes for real, without a
confirmation dialog). PCManFM runs inside a bubblewrap sandbox (``bwrap``) that holds only
the system's own files (read-only) and the three folders it may write: the tree and its own
HOME and runtime folder. Whatever the file manager is made to do, it cannot change a file
outside the tree (or its own settings), and the user's files are not even there to be seen.
Its XDG data folders hold only the MIME database, the icons and GLib's schemas, no
``applications``: opening a file launches no program.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from trainer.library.procs import alive, descendants, group_members, kill_group, kill_pids

PCMANFM = "/usr/bin/pcmanfm"
BWRAP = "/usr/bin/bwrap"
DBUS_DAEMON = "/usr/bin/dbus-daemon"
A11Y_SERVICE = Path("/usr/share/dbus-1/services/org.a11y.Bus.service")
SYSTEM_PYTHON = "/usr/bin/python3"
START_TIMEOUT_S = 10.0

PCMANFM_CONF = """[config]
bm_open_method=0

[volume]
mount_on_startup=0
mount_removable=0
autorun=0

[ui]
always_show_tabs=0
max_tab_chars=32
win_width={width}
win_height={height}
maximized=0
splitter_pos=150
media_in_new_tab=0
desktop_folder_new_win=0
change_tab_on_drop=1
close_on_unmount=1
focus_previous=0
side_pane_mode=hidden;places
view_mode=list
show_hidden=0
sort=name;ascending;
toolbar=navigation;
show_statusbar=1
pathbar_mode_buttons=0
"""

LIBFM_CONF = """[config]
single_click=0
use_trash=0
confirm_del=0
confirm_trash=0
show_thumbnail=0
thumbnail_local=0
thumbnail_max=0
si_unit=0
advanced_mode=0
terminal=
archiver=
force_startup_notify=0
backup_as_hidden=1
no_usb_trash=1
show_full_names=0
shadow_hidden=0
quick_exec=0
smart_desktop_autodrop=0
drop_default_action=auto
defer_content_test=0

[ui]
big_icon_size=48
small_icon_size=16
pane_icon_size=16
thumbnail_size=128
show_hidden=0

[places]
places_home=0
places_desktop=0
places_root=0
places_computer=0
places_trash=0
places_applications=0
places_network=0
places_unmounted=0
"""

BUS_CONF = """<!DOCTYPE busconfig PUBLIC "-//freedesktop//DTD D-Bus Bus Configuration 1.0//EN"
 "http://www.freedesktop.org/standards/dbus/1.0/busconfig.dtd">
<busconfig>
  <type>session</type>
  <listen>unix:path={socket}</listen>
  <servicedir>{services}</servicedir>
  <policy context="default">
    <allow send_destination="*" eavesdrop="true"/>
    <allow eavesdrop="true"/>
    <allow own="*"/>
  </policy>
</busconfig>
"""


def missing_programs() -> list[str]:
    """The Debian programs the files host needs and this machine lacks (with packages)."""
    need = {PCMANFM: "pcmanfm", BWRAP: "bubblewrap", DBUS_DAEMON: "dbus",
            "/usr/libexec/at-spi-bus-launcher": "at-spi2-core"}
    out = [f"{path} ({pkg})" for path, pkg in need.items() if not Path(path).exists()]
    probe = subprocess.run([SYSTEM_PYTHON, "-c", "import pyatspi"], capture_output=True) \
        if Path(SYSTEM_PYTHON).exists() else None
    if probe is None or probe.returncode != 0:
        out.append(f"{SYSTEM_PYTHON} with pyatspi (python3-pyatspi)")
    if not Path("/usr/lib/x86_64-linux-gnu/gtk-2.0/modules/libatk-bridge.so").exists() and \
            not list(Path("/usr/lib").glob("*/gtk-2.0/modules/libatk-bridge.so")):
        out.append("GTK2's atk-bridge module (libatk-adaptor)")
    return out


def check_programs() -> None:
    """RuntimeError naming what is missing (one line), or nothing."""
    missing = missing_programs()
    if missing:
        raise RuntimeError("the files host needs " + ", ".join(missing) + ": install them "
                           "with apt-get (or scripts/setup.sh)")


def private_env(home: Path, runtime: Path, display: str, bus: str | None) -> dict[str, str]:
    """The environment of a process that must not touch the user's files: HOME and every XDG
    folder inside ``home``, the runtime folder ``runtime``, the C.UTF-8 locale."""
    env = {"PATH": "/usr/bin:/bin", "DISPLAY": display, "HOME": str(home),
           "XDG_CONFIG_HOME": str(home / ".config"), "XDG_DATA_HOME": str(home / ".local/share"),
           "XDG_CACHE_HOME": str(home / ".cache"), "XDG_RUNTIME_DIR": str(runtime),
           "XDG_DATA_DIRS": str(home / "share"), "XDG_CONFIG_DIRS": str(home / "etc-xdg"),
           "TMPDIR": str(runtime), "LANG": "C.UTF-8", "LC_ALL": "C.UTF-8",
           "GIO_USE_VFS": "local", "GIO_USE_VOLUME_MONITOR": "unix", "GVFS_DISABLE_FUSE": "1",
           "GTK_MODULES": "gail:atk-bridge"}
    if bus is not None:
        env["DBUS_SESSION_BUS_ADDRESS"] = bus
    return env


def make_private_home(home: Path) -> None:
    """A private HOME (0700): its XDG folders, and a data folder with only the MIME database,
    the icon themes and GLib's settings schemas (no applications to open files with)."""
    for sub in (".config", ".local/share", ".cache", "etc-xdg", "share"):
        (home / sub).mkdir(parents=True, exist_ok=True)
    home.chmod(0o700)
    for name in ("mime", "icons", "glib-2.0"):
        link = home / "share" / name
        if not link.exists():
            link.symlink_to(f"/usr/share/{name}")


class SessionBus:
    """A private D-Bus session bus under ``directory`` whose only service is AT-SPI's bus."""

    def __init__(self, directory: Path, display: str) -> None:
        self.directory = Path(directory)
        self.display = display
        self.proc: subprocess.Popen | None = None
        self.socket = self.directory / "bus"
        self.address = f"unix:path={self.socket}"

    def start(self) -> SessionBus:
        """Start the daemon and wait for its socket; RuntimeError if it does not come up."""
        services = self.directory / "services"
        services.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(A11Y_SERVICE, services / A11Y_SERVICE.name)
        conf = self.directory / "session.conf"
        conf.write_text(BUS_CONF.format(socket=self.socket, services=services))
        home, runtime = self.directory / "home", self.directory / "run"
        make_private_home(home)
        runtime.mkdir(mode=0o700, exist_ok=True)
        self.proc = subprocess.Popen([DBUS_DAEMON, f"--config-file={conf}", "--nofork"],
                                     env=private_env(home, runtime, self.display, None),
                                     start_new_session=True, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.socket.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"dbus-daemon did not start its bus at {self.socket}")
            time.sleep(0.02)
        return self

    def pids(self) -> list[int]:
        """The daemon and what it started (the accessibility bus and registry)."""
        if self.proc is None or self.proc.poll() is not None:
            return []
        return sorted({self.proc.pid, *descendants(self.proc.pid),
                       *group_members(self.proc.pid)})

    def stop(self) -> None:
        """Stop the daemon and everything it activated (idempotent)."""
        rest = descendants(self.proc.pid) if self.proc is not None else []
        proc, self.proc = self.proc, None
        kill_group(proc)
        kill_pids([p for p in rest if alive(p)])


class FileManager:
    """PCManFM showing ``tree`` (inside ``state``) on ``display``, in a bubblewrap sandbox."""

    def __init__(self, state: Path, tree: Path, display: str, bus: str,
                 size: tuple[int, int], bus_dir: Path) -> None:
        self.state, self.tree = Path(state), Path(tree)
        self.bus_dir = Path(bus_dir)
        if self.state.resolve() not in self.tree.resolve().parents:
            raise ValueError(f"tree = {str(tree)!r}: must lie inside the state folder {state}")
        self.display, self.bus, self.size = display, bus, size
        self.home, self.runtime = self.state / "home", self.state / "run"
        self.proc: subprocess.Popen | None = None
        self._log = None

    def _configure(self) -> None:
        self.state.chmod(0o700)
        make_private_home(self.home)
        self.runtime.mkdir(mode=0o700, exist_ok=True)
        pcm = self.home / ".config/pcmanfm/default"
        pcm.mkdir(parents=True, exist_ok=True)
        (pcm / "pcmanfm.conf").write_text(PCMANFM_CONF.format(width=self.size[0],
                                                              height=self.size[1]))
        libfm = self.home / ".config/libfm"
        libfm.mkdir(parents=True, exist_ok=True)
        (libfm / "libfm.conf").write_text(LIBFM_CONF)

    def command(self) -> list[str]:
        """The sandboxed command line. Only the system's own files are there (``/usr``,
        ``/etc``, the font cache; read-only, on a read-only root) and, under an empty
        read-only ``/tmp``, the X socket, the host's bus folder (its sockets, read-only)
        and the three folders the file manager may write: the tree, its HOME and its
        runtime folder. The user's files, and everything beside the tree, are not in the
        sandbox at all."""
        args = [BWRAP, "--ro-bind", "/usr", "/usr", "--ro-bind", "/etc", "/etc"]
        for top in ("/bin", "/sbin", "/lib", "/lib64", "/lib32", "/libx32"):
            path = Path(top)
            if path.is_symlink():
                args += ["--symlink", os.readlink(path), top]
            elif path.is_dir():
                args += ["--ro-bind", top, top]
        for extra in ("/var/cache/fontconfig", "/var/lib/dbus"):
            args += ["--ro-bind-try", extra, extra]
        args += ["--proc", "/proc", "--dev", "/dev", "--tmpfs", "/tmp",
                 "--ro-bind", "/tmp/.X11-unix", "/tmp/.X11-unix",
                 "--ro-bind", str(self.bus_dir), str(self.bus_dir)]
        for path in (self.tree, self.home, self.runtime):
            args += ["--bind", str(path), str(path)]
        return [*args, "--remount-ro", "/tmp", "--remount-ro", "/", "--unshare-pid",
                "--unshare-ipc", "--die-with-parent", "--new-session", "--chdir",
                str(self.tree), PCMANFM, "--no-desktop", str(self.tree)]

    def start(self) -> FileManager:
        """Configure and start; returns once the process runs (the window comes later)."""
        self._configure()
        self._log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(self.command(), env=private_env(self.home, self.runtime,
                                                                     self.display, self.bus),
                                     start_new_session=True, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=self._log)
        return self

    @property
    def pid(self) -> int | None:
        """PCManFM's process id (inside the sandbox's parent), or None before it runs."""
        if self.proc is None:
            return None
        for pid in descendants(self.proc.pid):
            try:
                if Path(f"/proc/{pid}/comm").read_text().strip() == "pcmanfm":
                    return pid
            except OSError:
                continue
        return None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self) -> str:
        """The last lines the file manager wrote to stderr."""
        if self._log is None:
            return ""
        self._log.seek(0)
        lines = [ln for ln in self._log.read().decode(errors="replace").splitlines()
                 if ln.strip()]
        return " | ".join(lines[-3:])

    def pids(self) -> list[int]:
        if self.proc is None or self.proc.poll() is not None:
            return []
        return [self.proc.pid, *descendants(self.proc.pid)]

    def stop(self) -> None:
        """Stop the sandbox and the file manager in it (idempotent)."""
        rest = descendants(self.proc.pid) if self.proc is not None else []
        proc, self.proc = self.proc, None
        kill_group(proc)
        kill_pids([p for p in rest if alive(p)])
        if self._log is not None:
            self._log.close()
            self._log = None


def remove_state(state: Path) -> None:
    """Remove an episode's state folder (the tree, the private HOME) if it exists."""
    if state.exists():
        shutil.rmtree(state)
