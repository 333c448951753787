"""A recorded-response stand-in for a chat model: a real HTTP server that replays answers.

`RecordedChatServer` is an ``http.server`` on 127.0.0.1 (an ephemeral port, served from a
thread) speaking the OpenAI chat-completions protocol, ``POST /v1/chat/completions``. What it
answers was **written in advance** (``tests/trainer/craft/data/codegen/``, see its README): it
plays a model's part so that `trainer.lab.craft.codegen` can be tested end to end over real
HTTP, and it says nothing about what a real model would write. No yield figure follows from it.

The scenarios are played in order, one idea each; every request is checked against the step
the script expects next (``brief``, ``viability``, ``code``, ``repair-N``), told apart by the
prompt's opening words, and a request out of turn is answered HTTP 500 with the reason, so a
loop that asks the wrong thing fails loudly. Every request received is kept (`requests`: path,
headers, parsed body) for the tests to inspect. Other ``mode`` values make it misbehave as
a broken endpoint would: ``"status"`` answers ``status`` with a short body, ``"not_json"`` an
HTML page, ``"slow"`` sleeps ``delay_s`` first, ``"huge"`` sends more than a client's bound,
``"redirect"`` sends a 307 to another port.
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

DATA = Path(__file__).resolve().parent / "data" / "codegen"
SCENARIOS = ("good", "fixed_once", "never_fixed", "not_viable", "no_load", "no_block")
MODES = ("recorded", "status", "not_json", "slow", "huge", "redirect")

_OPENINGS = (("Write a design brief", "brief"), ("Critique this design brief", "viability"),
             ("Implement this design brief", "code"))
_REPAIR = re.compile(r"^The file env\.py below .*?\(repair attempt (\d+)\)", re.S)


@dataclass(frozen=True)
class RecordedRequest:
    """One request the server received."""

    path: str
    headers: dict[str, str]
    body: dict[str, Any]

    @property
    def prompt(self) -> str:
        """The last user message's text."""
        users = [m["content"] for m in self.body.get("messages", []) if m.get("role") == "user"]
        return users[-1] if users else ""


def request_step(body: dict[str, Any]) -> str:
    """Which step of the loop a request body asks for, from its user message's opening."""
    users = [m.get("content", "") for m in body.get("messages", []) if m.get("role") == "user"]
    text = users[-1] if users else ""
    for opening, step in _OPENINGS:
        if text.startswith(opening):
            return step
    m = _REPAIR.match(text)
    return f"repair-{m.group(1)}" if m else "unknown"


def load_script(scenarios: tuple[str, ...] = SCENARIOS) -> list[tuple[str, str, str]]:
    """(scenario, step, recorded answer) in play order, from ``data/codegen/script.json``."""
    doc = json.loads((DATA / "script.json").read_text())["scenarios"]
    return [(name, step, (DATA / name / f"{step}.md").read_text())
            for name in scenarios for step in doc[name]]


class RecordedChatServer:
    """A local chat-completions server replaying recorded answers (a test stand-in)."""

    def __init__(self, scenarios: tuple[str, ...] = SCENARIOS, *, mode: str = "recorded",
                 status: int = 500, delay_s: float = 0.0, huge_bytes: int = 2 << 20) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}: one of {', '.join(MODES)}")
        self.script = load_script(scenarios)
        self.mode, self.status, self.delay_s, self.huge_bytes = mode, status, delay_s, huge_bytes
        self.requests: list[RecordedRequest] = []
        self.played: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, args=(0.02,),
                                        daemon=True)

    @property
    def url(self) -> str:
        """The server's root, ``http://127.0.0.1:PORT``."""
        return f"http://127.0.0.1:{self._httpd.server_address[1]}"

    def __enter__(self) -> RecordedChatServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)

    def remaining(self) -> list[tuple[str, str]]:
        """(scenario, step) not yet played."""
        return [(s, step) for s, step, _ in self.script[len(self.played):]]

    def _answer(self, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        step = request_step(body)
        with self._lock:
            if len(self.played) >= len(self.script):
                return 500, {"error": f"recorded-response server: no recorded answer left for "
                                      f"a {step!r} request"}
            scenario, expected, text = self.script[len(self.played)]
            if step != expected:
                return 500, {"error": f"recorded-response server: scenario {scenario!r} "
                                      f"expects a {expected!r} request next, got {step!r}"}
            self.played.append((scenario, step))
        return 200, {"id": f"recorded-{len(self.played)}", "object": "chat.completion",
                     "model": body.get("model"),
                     "choices": [{"index": 0, "finish_reason": "stop",
                                  "message": {"role": "assistant", "content": text}}],
                     "usage": {"prompt_tokens": 0, "completion_tokens": 0}}

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:  # quiet
                pass

            def _send(self, status: int, data: bytes, ctype: str = "application/json",
                      extra: dict[str, str] | None = None) -> None:
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(data)))
                for k, v in (extra or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                try:
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up first (its timeout)

            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                try:
                    body = json.loads(raw)
                except json.JSONDecodeError:
                    body = {}
                server.requests.append(RecordedRequest(self.path, dict(self.headers), body))
                if server.mode == "status":
                    self._send(server.status, b'{"error": "model is loading"}')
                elif server.mode == "not_json":
                    self._send(200, b"<html><body>gateway says hello</body></html>", "text/html")
                elif server.mode == "huge":
                    self._send(200, b" " * server.huge_bytes)
                elif server.mode == "redirect":
                    self._send(307, b"", extra={"Location": "http://127.0.0.1:9/elsewhere"})
                else:
                    if server.mode == "slow":
                        time.sleep(server.delay_s)
                    if self.path != "/v1/chat/completions":
                        self._send(404, b'{"error": "not found"}')
                        return
                    status, doc = server._answer(body)
                    self._send(status, json.dumps(doc).encode())

        return Handler
