"""A minimal client of an OpenAI-compatible chat-completions endpoint, over the standard library.

It POSTs ``{"model", "messages", "temperature", "seed", "max_tokens", "stream": false}`` as
JSON to ``{base}/v1/chat/completions`` and reads ``choices[0].message.content``. The endpoint
may be given as the server's root (``http://127.0.0.1:8080``, llama.cpp's ``llama-server``),
as a base URL ending in ``/v1`` (``http://127.0.0.1:11434/v1``, Ollama's OpenAI-compatible
API), or as the full ``.../v1/chat/completions`` URL.

- An API key, where the server wants one, comes from an environment variable named by the
  caller (`ChatClient` ``api_key_env``) and is sent as ``Authorization: Bearer KEY``. The key
  is read at each request, never stored on the client, never logged, and never part of an
  error message or a repr.
- Redirects are refused, so the key never follows one to another host; a server on this
  machine (``localhost``, 127.0.0.0/8, ``::1``) is reached directly, never through the
  ``http_proxy`` of the environment.
- Each request has a timeout (``timeout_s``, for connecting and for the whole answer) and the
  answer a size bound (``max_response_bytes``); a longer or larger one is an error.
- Every failure is one `ChatError` line naming the URL and what happened: the HTTP status and
  the start of the body, a refused connection, a timeout, an answer that is not JSON or has no
  message.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

CHAT_PATH = "/v1/chat/completions"
DEFAULT_TIMEOUT_S = 600.0
DEFAULT_MAX_RESPONSE_BYTES = 4 << 20
_CHUNK = 64 << 10
_ERROR_BODY_CHARS = 300
_ROLES = ("system", "user", "assistant")


class ChatError(RuntimeError):
    """The endpoint could not give an answer; ``str()`` is one line naming the URL and why."""


def chat_url(endpoint: str) -> str:
    """The chat-completions URL for ``endpoint`` (a server root, a ``/v1`` base or the full URL).

    Raises ValueError naming the value for anything but an http(s) URL with a host and no
    query, fragment or credentials.
    """
    if not isinstance(endpoint, str) or not endpoint.strip():
        raise ValueError(f"endpoint {endpoint!r}: must be an http(s) URL such as "
                         "http://127.0.0.1:8080")
    parsed = urllib.parse.urlsplit(endpoint.strip())
    if parsed.scheme not in ("http", "https") or not parsed.hostname:
        raise ValueError(f"endpoint {endpoint!r}: must be an http(s) URL with a host, such as "
                         "http://127.0.0.1:8080")
    if parsed.query or parsed.fragment:
        raise ValueError(f"endpoint {endpoint!r}: must have no query or fragment")
    if parsed.username or parsed.password:
        raise ValueError("endpoint: must carry no credentials in the URL; name the API key's "
                         "environment variable instead")
    path = parsed.path.rstrip("/")
    if path.endswith(CHAT_PATH):
        pass
    elif path.endswith("/v1"):
        path += CHAT_PATH[len("/v1"):]
    else:
        path += CHAT_PATH
    return urllib.parse.urlunsplit((parsed.scheme, parsed.netloc, path, "", ""))


@dataclass(frozen=True)
class ChatReply:
    """One answer: the message text, why it stopped, the token usage the server reported."""

    content: str
    finish_reason: str | None = None
    model: str | None = None
    usage: dict[str, Any] = field(default_factory=dict)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """Turns every redirect into an HTTPError, so no header (the key) goes elsewhere."""

    def redirect_request(self, req: Any, fp: Any, code: int, msg: str, headers: Any,
                         newurl: str) -> None:
        return None


def _is_loopback(host: str | None) -> bool:
    if not host:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _opener(url: str) -> urllib.request.OpenerDirector:
    """No redirects; no proxy for a server on this machine (``http_proxy`` is for others)."""
    handlers: list[Any] = [_NoRedirect]
    if _is_loopback(urllib.parse.urlsplit(url).hostname):
        handlers.append(urllib.request.ProxyHandler({}))
    return urllib.request.build_opener(*handlers)


def _messages(messages: Sequence[Mapping[str, str]]) -> list[dict[str, str]]:
    if not messages:
        raise ValueError("messages: must hold at least one message")
    out = []
    for i, m in enumerate(messages):
        role, content = m.get("role"), m.get("content")
        if role not in _ROLES:
            raise ValueError(f"messages[{i}].role {role!r}: must be one of {', '.join(_ROLES)}")
        if not isinstance(content, str):
            raise ValueError(f"messages[{i}].content: must be a string, not "
                             f"{type(content).__name__}")
        out.append({"role": role, "content": content})
    return out


class ChatClient:
    """Chat completions from one endpoint and model.

    ``api_key_env`` names the environment variable holding the key (None: no key is sent);
    a variable that is unset or empty is a `ChatError` naming the variable (when the client
    is made, and at any request after the variable went away), never a request without
    the key.
    """

    def __init__(self, endpoint: str, model: str, *, api_key_env: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S,
                 max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES) -> None:
        self.url = chat_url(endpoint)
        if not isinstance(model, str) or not model.strip():
            raise ValueError(f"model {model!r}: must be a non-empty name")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s {timeout_s!r}: must be > 0")
        if not isinstance(max_response_bytes, int) or max_response_bytes < 1024:
            raise ValueError(f"max_response_bytes {max_response_bytes!r}: must be an integer "
                             ">= 1024")
        if api_key_env is not None and (not api_key_env or "=" in api_key_env):
            raise ValueError(f"api_key_env {api_key_env!r}: must be an environment variable's "
                             "name")
        self.model = model
        self.api_key_env = api_key_env
        self.timeout_s = float(timeout_s)
        self.max_response_bytes = max_response_bytes
        self.requests = 0
        self._headers()  # an unset key variable is an error now, not at the first request

    def __repr__(self) -> str:
        return (f"ChatClient(url={self.url!r}, model={self.model!r}, "
                f"api_key_env={self.api_key_env!r})")

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key_env is not None:
            key = os.environ.get(self.api_key_env, "")
            if not key:
                raise ChatError(f"{self.url}: the API key's environment variable "
                                f"{self.api_key_env} is unset or empty")
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def complete(self, messages: Sequence[Mapping[str, str]], *, temperature: float = 0.7,
                 seed: int | None = None, max_tokens: int | None = None) -> ChatReply:
        """The model's answer to ``messages`` (``[{"role", "content"}, ...]``)."""
        body: dict[str, Any] = {"model": self.model, "messages": _messages(messages),
                                "temperature": float(temperature), "stream": False}
        if seed is not None:
            body["seed"] = int(seed)
        if max_tokens is not None:
            if not isinstance(max_tokens, int) or max_tokens < 1:
                raise ValueError(f"max_tokens {max_tokens!r}: must be a positive integer")
            body["max_tokens"] = max_tokens
        request = urllib.request.Request(self.url, data=json.dumps(body).encode(),
                                         headers=self._headers(), method="POST")
        self.requests += 1
        started = time.monotonic()
        raw = self._send(request, started)
        log.debug("%s: %d bytes in %.2f s", self.url, len(raw), time.monotonic() - started)
        return self._parse(raw)

    def _send(self, request: urllib.request.Request, started: float) -> bytes:
        try:
            with _opener(self.url).open(request, timeout=self.timeout_s) as response:
                return self._read(response, started)
        except urllib.error.HTTPError as exc:
            detail = _body_start(exc)
            where = f" (to {exc.headers.get('Location')})" if 300 <= exc.code < 400 else ""
            raise ChatError(f"{self.url}: HTTP {exc.code} {exc.reason}{where}"
                            f"{': ' + detail if detail else ''}") from None
        except urllib.error.URLError as exc:
            reason = exc.reason
            if isinstance(reason, TimeoutError):
                raise ChatError(f"{self.url}: no answer within {self.timeout_s:g} s") from None
            raise ChatError(f"{self.url}: cannot connect ({reason})") from None
        except TimeoutError:
            raise ChatError(f"{self.url}: no answer within {self.timeout_s:g} s") from None
        except (ConnectionError, OSError) as exc:
            raise ChatError(f"{self.url}: connection failed ({exc})") from None

    def _read(self, response: Any, started: float) -> bytes:
        chunks: list[bytes] = []
        size = 0
        while True:
            if time.monotonic() - started > self.timeout_s:
                raise ChatError(f"{self.url}: no complete answer within {self.timeout_s:g} s")
            chunk = response.read1(_CHUNK)
            if not chunk:
                return b"".join(chunks)
            size += len(chunk)
            if size > self.max_response_bytes:
                raise ChatError(f"{self.url}: answer larger than max_response_bytes "
                                f"{self.max_response_bytes}")
            chunks.append(chunk)

    def _parse(self, raw: bytes) -> ChatReply:
        try:
            doc = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            start = raw[:80].decode("utf-8", "replace")
            raise ChatError(f"{self.url}: answer is not JSON (starts {start!r})") from None
        if isinstance(doc, dict) and doc.get("error"):
            raise ChatError(f"{self.url}: the server answered an error: "
                            f"{str(doc['error'])[:_ERROR_BODY_CHARS]}")
        try:
            choice = doc["choices"][0]
            content = choice["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise ChatError(f"{self.url}: answer has no choices[0].message.content") from None
        if not isinstance(content, str):
            raise ChatError(f"{self.url}: choices[0].message.content is "
                            f"{type(content).__name__}, not text")
        usage = doc.get("usage") if isinstance(doc.get("usage"), dict) else {}
        return ChatReply(content=content, finish_reason=choice.get("finish_reason"),
                         model=doc.get("model"), usage=usage)


def _body_start(exc: urllib.error.HTTPError) -> str:
    try:
        data = exc.read(_ERROR_BODY_CHARS * 4)
    except (OSError, ValueError):
        return ""
    return " ".join(data.decode("utf-8", "replace").split())[:_ERROR_BODY_CHARS]
