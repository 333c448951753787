"""One host computer: Xvfb, the task server, Chromium showing a MiniWoB++ task, the HID driver.

:class:`WebHost` starts the parts in order and stops them in reverse, also when starting
fails half way; used as a context manager nothing it started outlives the ``with`` block.
:meth:`WebHost.ready` is the JSON line ``pinfactory webhost run`` prints once all is up.
"""

from __future__ import annotations

import json
from typing import Any

from trainer.hosts.webhost.chromium import CHROMEDRIVER, CHROMIUM, Browser, Window
from trainer.hosts.webhost.hid_driver import HostHidDriver
from trainer.hosts.webhost.page import TaskPage, TaskServer, check_task
from trainer.hosts.webhost.xserver import ScreenMode, XServer, check_display


class WebHost:
    """A host at ``mode`` on ``display`` (None: start Xvfb on a free number; a display given
    with ``start_x=False`` must already be running) showing ``task``."""

    def __init__(self, task: str = "click-test", *, mode: ScreenMode | str = "1280x720x24",
                 display: str | None = None, start_x: bool = True,
                 chromium: str = CHROMIUM, chromedriver: str = CHROMEDRIVER,
                 timeout_s: float = 5.0) -> None:
        self.task = check_task(task)
        self.mode = ScreenMode.parse(mode) if isinstance(mode, str) else mode
        self._display = display
        self.start_x = start_x
        self.chromium = chromium
        self.chromedriver = chromedriver
        self.timeout_s = timeout_s
        self.xserver: XServer | None = None
        self.server: TaskServer | None = None
        self.browser: Browser | None = None
        self.driver: HostHidDriver | None = None
        self.page: TaskPage | None = None

    @property
    def display(self) -> str:
        if self.xserver is not None and self.xserver.display is not None:
            return self.xserver.display
        if self._display is None:
            raise RuntimeError("the host is not started")
        return self._display

    @property
    def url(self) -> str:
        assert self.server is not None
        return self.server.task_url(self.task)

    def start(self) -> WebHost:
        """Start everything; on any failure stop what started and re-raise."""
        try:
            if self.start_x:
                self.xserver = XServer(self.mode, self._display).start()
            else:
                if self._display is None:
                    raise ValueError("display: required when the host does not start Xvfb")
                check_display(self._display)
            self.server = TaskServer()
            self.browser = Browser(self.display, self.url, Window(0, 0, self.mode.width,
                                                                  self.mode.height),
                                   binary=self.chromium, driver=self.chromedriver,
                                   timeout_s=self.timeout_s).start()
            self.page = TaskPage(self.browser.driver, self.url)
            self.browser.call(self.page.instrument)
            self.driver = HostHidDriver(self.display).start()
        except BaseException:
            self.stop()
            raise
        return self

    def restart_browser(self) -> None:
        """A clean browser session after the old one stopped answering."""
        assert self.browser is not None
        self.browser.restart()
        self.page = TaskPage(self.browser.driver, self.url)
        self.browser.call(self.page.instrument)

    def pids(self) -> list[int]:
        """Processes this host started that are alive now."""
        pids = list(self.browser.pids) if self.browser is not None else []
        if self.xserver is not None and self.xserver.running:
            pids.append(self.xserver.pid)
        return sorted(pids)

    def ready(self) -> dict[str, Any]:
        """What a device (or a person) needs to attach: display, mode, nodes, URL, origin."""
        assert self.driver is not None and self.browser is not None
        return {"event": "ready", "display": self.display, "mode": str(self.mode),
                "task": self.task, "url": self.url, "hid": self.driver.paths,
                "content_origin": list(self.browser.content_origin), "pids": self.pids()}

    def ready_line(self) -> str:
        return json.dumps(self.ready(), sort_keys=True)

    def stop(self) -> None:
        """Stop in reverse order (idempotent); each part is stopped even if another fails."""
        first: BaseException | None = None
        self.page = None
        for part in ("driver", "browser", "server", "xserver"):
            obj = getattr(self, part)
            setattr(self, part, None)
            if obj is None:
                continue
            try:
                obj.close() if part in ("driver", "server") else obj.stop()
            except BaseException as exc:  # noqa: BLE001 - stop the rest, then report it
                first = first or exc
        if first is not None:
            raise first

    def __enter__(self) -> WebHost:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
