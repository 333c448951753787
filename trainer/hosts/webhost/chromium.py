"""Debian's Chromium on an X display, driven by Selenium through Debian's chromedriver.

The browser is the unmodified ``/usr/bin/chromium`` from the ``chromium`` package; Selenium
talks to it through ``/usr/bin/chromedriver`` from ``chromium-driver`` (the same version),
which is the channel the host harness uses to read the task's state. Chromium is **not**
headless: it renders into an app window (``--app``, no tabs or toolbar) at a known position
and size on the Xvfb display, so the screen capture sees what a user would. The profile is a
fresh throwaway directory (no first-run dialogs, no default-browser check, no sync, no
translation bar), removed on stop.

chromedriver runs in a process group of its own and Chromium inherits it; stopping quits the
session, kills the group, then kills any process still holding the profile directory, so
nothing is left behind, also when the page or the driver stopped answering.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
from dataclasses import dataclass
from typing import Any

from trainer.hosts.webhost.xserver import check_display
from trainer.library.procs import kill_group, kill_pids, pids_with

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--no-first-run", "--no-default-browser-check", "--disable-sync", "--disable-translate",
    "--disable-features=Translate,MediaRouter,OptimizationHints", "--disable-extensions",
    "--disable-background-networking", "--disable-component-update", "--password-store=basic",
    "--disable-gpu", "--no-sandbox", "--disable-dev-shm-usage", "--force-device-scale-factor=1",
    "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
    "--disable-backgrounding-occluded-windows", "--hide-crash-restore-bubble",
    # a frame as soon as the page changes, not at the next 60 Hz tick: a step that waits for
    # the repaint of its click waits about half as long
    "--disable-gpu-vsync", "--disable-frame-rate-limit",
)


class BrowserTimeout(RuntimeError):
    """The page or the driver did not answer within the browser's timeout."""


@dataclass(frozen=True)
class Window:
    """Where the browser window goes on the screen, in screen pixels."""

    x: int = 0
    y: int = 0
    width: int = 1280
    height: int = 720


def find_binary(path: str, package: str) -> str:
    """``path`` if it is an executable (or a name on PATH); RuntimeError naming the package."""
    exe = shutil.which(path)
    if exe is None:
        raise RuntimeError(f"{path} not found: install Debian's {package} package "
                           f"(apt-get install {package}, or scripts/setup.sh)")
    return exe


class Browser:
    """Chromium showing ``url`` in an app window on X ``display``."""

    def __init__(self, display: str, url: str, window: Window = Window(), *,
                 binary: str = CHROMIUM, driver: str = CHROMEDRIVER,
                 timeout_s: float = 5.0) -> None:
        self.display = display
        self.url = url
        self.window = window
        self.binary = binary
        self.driver_path = driver
        self.timeout_s = timeout_s
        self.driver: Any = None
        self.profile: str | None = None
        self._service: Any = None
        self.content_origin = (0, 0)

    def start(self) -> Browser:
        """Launch the browser and wait until the page has loaded; RuntimeError if not."""
        binary = find_binary(self.binary, "chromium")
        driver = find_binary(self.driver_path, "chromium-driver")
        check_display(self.display)
        from selenium import webdriver
        from selenium.common.exceptions import WebDriverException
        from selenium.webdriver.chrome.service import Service

        self.profile = tempfile.mkdtemp(prefix="pinfactory-chromium-")
        opts = webdriver.ChromeOptions()
        opts.binary_location = binary
        w = self.window
        for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", f"--app={self.url}",
                     f"--window-position={w.x},{w.y}", f"--window-size={w.width},{w.height}"):
            opts.add_argument(flag)
        env = {**os.environ, "DISPLAY": self.display}
        try:
            self._service = Service(driver, env=env, popen_kw={"start_new_session": True})
            self.driver = webdriver.Chrome(service=self._service, options=opts)
            self.driver.command_executor.client_config.timeout = self.timeout_s
            self.driver.set_script_timeout(self.timeout_s)
            self.driver.set_page_load_timeout(self.timeout_s * 2)
            self.content_origin = self._content_origin()
        except WebDriverException as exc:
            self.stop()
            msg = (exc.msg or str(exc)).strip().splitlines()[0]
            raise RuntimeError(f"chromium on {self.display} did not start: {msg}") from None
        except BaseException:
            self.stop()
            raise
        return self

    def _content_origin(self) -> tuple[int, int]:
        """Screen position of the page's (0, 0): the window's place plus its frame."""
        sx, sy, ow, oh, iw, ih = self.driver.execute_script(
            "return [window.screenX, window.screenY, window.outerWidth, window.outerHeight,"
            " window.innerWidth, window.innerHeight];")
        return int(sx + (ow - iw) // 2), int(sy + oh - ih)

    def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` against the driver; BrowserTimeout (one line) if the page or the
        driver stops answering or the session is gone."""
        from selenium.common.exceptions import WebDriverException
        from urllib3.exceptions import HTTPError

        if self.driver is None:
            raise BrowserTimeout("the browser is not running")
        try:
            return fn(*args)
        except (WebDriverException, HTTPError, TimeoutError, OSError) as exc:
            text = getattr(exc, "msg", None) or str(exc) or type(exc).__name__
            raise BrowserTimeout(f"the page at {self.url} did not answer within "
                                 f"{self.timeout_s:g} s ({text.strip().splitlines()[0]})"
                                 ) from None

    @property
    def pids(self) -> list[int]:
        """Processes of this browser still alive (chromedriver and everything of Chromium)."""
        found = pids_with(self.profile) if self.profile else []
        proc = getattr(self._service, "process", None)
        if proc is not None and proc.poll() is None:
            found.append(proc.pid)
        return sorted(set(found))

    def stop(self) -> None:
        """Quit the session (bounded), kill what remains, remove the profile (idempotent)."""
        driver, self.driver = self.driver, None
        if driver is not None:
            try:
                driver.command_executor.client_config.timeout = 2
            except AttributeError:
                pass
            quitter = threading.Thread(target=_quiet_quit, args=(driver,), daemon=True)
            quitter.start()
            quitter.join(timeout=3)
        proc = getattr(self._service, "process", None)
        if proc is not None:
            kill_group(proc)
        if self.profile is not None:
            kill_pids(pids_with(self.profile))
            shutil.rmtree(self.profile, ignore_errors=True)
            self.profile = None
        self._service = None

    def restart(self) -> Browser:
        """Stop and start again (a clean session after the old one went stale)."""
        self.stop()
        return self.start()

    def __enter__(self) -> Browser:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _quiet_quit(driver: Any) -> None:
    try:
        driver.quit()
    except Exception:  # noqa: BLE001 - the session may already be gone; the group is killed
        pass
