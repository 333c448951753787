"""The files teacher through the device: `pinfactory device run` captures the host's screen
(x11) and writes the absolute mouse's reports; the policy server answers with the teacher.

:class:`TeacherHandler` is a policy-server handler (:class:`trainer.library.serve.handler.
Handler`) that answers every DATA packet with the teacher's next pointer move as the action
of the device's absolute mapping (``mapping = "absolute"``, ``button = "click"``: x, y over
the whole screen in -1..1, click if > 0). The teacher reads the window's layout when the
packet arrives; the frame the device sent is not used (the teacher is privileged; a pixel
student would read it). :class:`TeacherServer` runs such a server in a thread of this
process; :func:`play_files_device` plays one episode: the env resets the host on the seed, then
one `device run --decisions 1` per decision (the device's own process, capture, bridge and
HID sink, as deployed) until the tree (and window) show the task done.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

from bridge import Data
from trainer.hosts.fileshost.files_env import FilesEnv
from trainer.hosts.fileshost.files_teacher import FilesTeacher
from trainer.hosts.webhost.device_config import device_config, device_run
from trainer.library.serve.handler import Handler, Session
from trainer.library.serve.policy_server import PolicyServer


class TeacherHandler(Handler):
    """Answers each packet with the files teacher's next move (pointer only)."""

    kind = "files-teacher"

    def __init__(self, teacher: FilesTeacher) -> None:
        if teacher.env.text:
            raise ValueError("teacher: its env has the keyboard (text=True); the device's "
                             "absolute-pointer sink plays only the pointer tasks")
        self.teacher = teacher
        self.answered = 0

    def handle(self, session: Session, data: Data) -> Any:
        self.answered += 1
        return self.teacher.act()

    def describe(self) -> dict[str, Any]:
        return {"policy": "files teacher (AT-SPI layout)", "task": self.teacher.env.host.task}


class TeacherServer:
    """A policy server with ``handler`` on 127.0.0.1 (a free port), in a thread."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.port = 0
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="teacher-server",
                                        daemon=True)
        self._listener: Any = None

    def start(self) -> TeacherServer:
        self._thread.start()
        fut = asyncio.run_coroutine_threadsafe(
            PolicyServer(self.handler).listen("tcp", "127.0.0.1", 0), self._loop)
        self._listener = fut.result(timeout=10)
        self.port = int(self._listener.port)
        return self

    def stop(self) -> None:
        if self._listener is not None:
            async def close() -> None:
                self._listener.close()
                await self._listener.wait_closed()
            asyncio.run_coroutine_threadsafe(close(), self._loop).result(timeout=10)
            self._listener = None
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
        self._loop.close()

    def __enter__(self) -> TeacherServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_device_config(env: FilesEnv, port: int, path: Path) -> Path:
    """The device's config for the env's host: x11 capture of its display, server-only (no
    encoder: the teacher needs no features), the absolute mouse's node, the server's port."""
    path.write_text(device_config(env.host.ready(), "unused", port, encoder_mode="server-only",
                                  deadline_ms=5000.0, fps=30.0))
    return path


def play_files_device(env: FilesEnv, teacher: FilesTeacher, cfg: Path, seed: int,
                decisions: int = 20) -> tuple[bool, int, list[float]]:
    """One episode through the device; (won, decisions made, each run's wall seconds)."""
    env.reset(seed=seed)
    teacher.reset()
    wall: list[float] = []
    for n in range(1, decisions + 1):
        t0 = time.perf_counter()
        device_run(cfg, 1)
        wall.append(time.perf_counter() - t0)
        env.settle()  # the host shows what the click did
        if env.host.done():
            return True, n, wall
    return False, decisions, wall
