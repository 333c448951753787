"""MiniWoB++ task pages: served from the installed ``miniwob`` package, read through Selenium.

:class:`TaskServer` serves the package's ``html/`` directory on 127.0.0.1 (a local
``http.server``; nothing is downloaded). :class:`TaskPage` reads a task's instruction,
reward and done flag from the page's globals exactly as MiniWoB++'s own Selenium instance
does (``core.getUtterance()``, ``WOB_DONE_GLOBAL``, ``WOB_REWARD_GLOBAL``,
``WOB_RAW_REWARD_GLOBAL``, ``WOB_REWARD_REASON``), starts episodes as it does
(``Math.seedrandom``, ``core.startEpisodeReal()``), and installs a small capture-phase
listener that records what the page received from the host's input: the element under each
mouse press (``document.elementFromPoint``: its tag, id, text and bounding box), and how
many mouse-up and key-up events arrived, which is how a step knows its input was delivered,
and where the last mouse move reached the page.

It also adds a one-pixel frame mark (a custom ``<pf-mark>`` element, outside ``body``, fixed
at the viewport's bottom-right corner, far from the task area; no task selector matches it).
:meth:`TaskPage.settle` with ``mark`` gives it a new colour (near white: 248..255 in each
channel) once the input arrived and the page's handlers ran, so the page's next frame holds
both the colour and the page's response; once :func:`wait_mark` sees that colour on the X
screen, that frame is on the screen (the compositor puts a frame to X as a whole), so a grab
taken then is not stale. This replaces waiting two animation frames (about 1/30 s at the
page's 60 frames/s) with a wait for the frame itself.
"""

from __future__ import annotations

import difflib
import functools
import json
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

TASK_WIDTH, TASK_HEIGHT = 160, 210  # MiniWoB++'s #wrap: the task area at the page's top left


def html_dir() -> Path:
    """The ``html/`` directory of the installed ``miniwob`` package."""
    try:
        import miniwob
    except ImportError:
        raise RuntimeError("the miniwob package is not installed: pip install -e '.[browser]'"
                           ) from None
    return Path(miniwob.__file__).parent / "html"


def task_names() -> list[str]:
    """Every MiniWoB++ task the package has a page for (``html/miniwob/*.html``)."""
    return sorted(p.stem for p in (html_dir() / "miniwob").glob("*.html"))


def check_task(task: str) -> str:
    """Return ``task`` if MiniWoB++ has it; ValueError listing near names otherwise."""
    names = task_names()
    if task in names:
        return task
    near = difflib.get_close_matches(task, names, n=4, cutoff=0.5)
    hint = f"near names: {', '.join(near)}" if near else f"e.g. {', '.join(names[:4])}"
    raise ValueError(f"task = {task!r}: MiniWoB++ has no such task ({len(names)} tasks; {hint})")


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        pass


class TaskServer:
    """An HTTP server on 127.0.0.1 (a free port) for the package's task pages."""

    def __init__(self, port: int = 0) -> None:
        handler = functools.partial(_QuietHandler, directory=str(html_dir()))
        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        self.httpd.daemon_threads = True
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="task-server",
                                        daemon=True)
        self._thread.start()

    @property
    def base_url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def task_url(self, task: str) -> str:
        """The URL of a task's page; ValueError for a task MiniWoB++ does not have."""
        return f"{self.base_url}miniwob/{check_task(task)}.html"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> TaskServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# Installed once per document; `token` tells a step whether the page navigated since.
# Returns [token, mark left, mark top] (the frame mark's page pixel).
INSTRUMENT_JS = """
if (!window.__pf) {
  window.__pf = {token: arguments[0], downs: 0, ups: 0, keyups: 0, moves: 0, mx: null,
                 my: null, last: null, wake: null};
  var describe = function (el, x, y) {
    if (!el) { return null; }
    var r = el.getBoundingClientRect();
    return {tag: el.tagName.toLowerCase(), id: el.id || '',
            text: (el.innerText || el.value || '').replace(/\\s+/g, ' ').trim().slice(0, 200),
            bbox: [r.left, r.top, r.width, r.height], x: x, y: y};
  };
  var wake = function () { if (window.__pf.wake) { window.__pf.wake(); } };
  window.addEventListener('mousedown', function (e) {
    window.__pf.downs++;
    window.__pf.last = describe(document.elementFromPoint(e.clientX, e.clientY),
                                e.clientX, e.clientY);
  }, true);
  window.addEventListener('mouseup', function () { window.__pf.ups++; wake(); }, true);
  window.addEventListener('keyup', function () { window.__pf.keyups++; wake(); }, true);
  window.addEventListener('mousemove', function (e) {
    window.__pf.moves++; window.__pf.mx = e.clientX; window.__pf.my = e.clientY; wake();
  }, true);
}
var mark = document.getElementById('__pf_mark');
if (!mark) {
  mark = document.createElement('pf-mark');
  mark.id = '__pf_mark';
  mark.style.cssText = 'position: fixed; right: 0; bottom: 0; width: 1px; height: 1px;' +
    ' display: block; pointer-events: none; z-index: 2147483647; margin: 0; padding: 0;' +
    ' border: 0; background: rgb(248, 248, 248);';
  document.documentElement.appendChild(mark);
}
var r = mark.getBoundingClientRect();
return [window.__pf.token, Math.round(r.left), Math.round(r.top)];
"""

_STATE_FN = """
function pfState() {
  var pf = window.__pf || null;
  var u = (typeof core !== 'undefined') ? core.getUtterance() : '';
  return {done: (typeof WOB_DONE_GLOBAL !== 'undefined') ? WOB_DONE_GLOBAL : null,
          reward: (typeof WOB_REWARD_GLOBAL !== 'undefined') ? WOB_REWARD_GLOBAL : 0,
          raw_reward: (typeof WOB_RAW_REWARD_GLOBAL !== 'undefined') ? WOB_RAW_REWARD_GLOBAL
                                                                    : 0,
          reason: (typeof WOB_REWARD_REASON !== 'undefined') ? WOB_REWARD_REASON : null,
          utterance: (typeof u === 'object' && u) ? u.utterance : u,
          url: location.href, token: pf ? pf.token : null,
          downs: pf ? pf.downs : 0, ups: pf ? pf.ups : 0, keyups: pf ? pf.keyups : 0,
          moves: pf ? pf.moves : 0, last: pf ? pf.last : null};
}
"""

STATE_JS = _STATE_FN + "return pfState();"

# Waits in the page until it has seen ``ups`` mouse-ups and ``keyups`` key-ups in all (woken
# by the input listeners, no polling, and checked once the event's own handlers ran) and,
# with ``at`` = [x, y, moved], a mouse move to that page pixel when ``moved`` and the hover
# state there applied (the element under it matches :hover, checked every animation frame),
# or navigated, or ``timeout`` ms passed. Then, with ``frame``: with a ``mark`` colour, gives
# the frame mark that colour (the next frame holds it and everything the page did so far)
# and answers at once; without, answers after two animation frames.
SETTLE_JS = _STATE_FN + """
var wantUps = arguments[0], wantKeys = arguments[1], token = arguments[2];
var frame = arguments[3], timeout = arguments[4], at = arguments[5], mark = arguments[6];
var done = arguments[arguments.length - 1];
var finished = false, timer = null;
var finish = function () {
  if (finished) { return; }
  finished = true;
  if (window.__pf) { window.__pf.wake = null; }
  if (timer !== null) { clearTimeout(timer); }
  if (!frame) { done(pfState()); return; }
  if (mark) {
    var el = document.getElementById('__pf_mark');
    if (el) { el.style.background = mark; }
    done(pfState());
    return;
  }
  requestAnimationFrame(function () { requestAnimationFrame(function () {
    done(pfState()); }); });
};
var check = function () {
  if (finished) { return; }
  var pf = window.__pf;
  if (!pf || pf.token !== token) { finished = true; done(pfState()); return; }
  if (pf.ups < wantUps || pf.keyups < wantKeys) { return; }
  if (at) {
    if (at[2] && (pf.mx !== at[0] || pf.my !== at[1])) { return; }
    var el = document.elementFromPoint(at[0], at[1]);
    if (el && !el.matches(':hover')) { return; }
  }
  finish();
};
var poll = function () { check(); if (!finished) { requestAnimationFrame(poll); } };
if (window.__pf && window.__pf.token === token) {
  window.__pf.wake = function () { setTimeout(check, 0); };  // after the event's handlers
}
timer = setTimeout(finish, timeout);
if (at) { poll(); } else { check(); }
"""

# Elements a DOM-reading policy may target, with their boxes in page (CSS) pixels.
ELEMENTS_JS = """
var out = [];
var els = document.querySelectorAll(arguments[0]);
for (var i = 0; i < els.length; i++) {
  var el = els[i], r = el.getBoundingClientRect();
  if (r.width <= 0 || r.height <= 0) { continue; }
  var st = window.getComputedStyle(el);
  if (st.visibility === 'hidden' || st.display === 'none') { continue; }
  // a point of the element that is not covered by another one (centre first)
  var point = null;
  for (var k = 0; k < 25 && point === null; k++) {
    var fx = [0.5, 0.3, 0.7, 0.1, 0.9][k % 5], fy = [0.5, 0.3, 0.7, 0.1, 0.9][(k / 5) | 0];
    var px = r.left + fx * r.width, py = r.top + fy * r.height;
    var hit = document.elementFromPoint(px, py);
    if (hit && (hit === el || el.contains(hit))) { point = [px, py]; }
  }
  out.push({tag: el.tagName.toLowerCase(), id: el.id || '', cls: el.className || '',
            text: (el.innerText || el.value || '').replace(/\\s+/g, ' ').trim(),
            value: el.value || '', focused: document.activeElement === el,
            bbox: [r.left, r.top, r.width, r.height], point: point});
}
return out;
"""


class TaskPage:
    """One MiniWoB++ task in a browser driven by a Selenium ``driver``."""

    def __init__(self, driver: Any, url: str) -> None:
        self.driver = driver
        self.url = url
        self._token = 0
        self.mark_point: tuple[int, int] | None = None
        self.mark = 0

    def open(self) -> None:
        """Load the task page and wait for its START cover (the page is ready)."""
        self.driver.get(self.url)
        self.instrument()

    def instrument(self) -> int:
        """Install the input listener and the frame mark (once per document); returns the
        document's token."""
        self._token += 1
        token, left, top = self.driver.execute_script(INSTRUMENT_JS, self._token)
        self.mark_point, self.mark = (int(left), int(top)), 0
        return int(token)

    def start_episode(self, seed: int | None = None) -> dict[str, Any]:
        """End any episode, seed the task's generator and start a fresh one; the state."""
        if not self.driver.execute_script("return typeof core !== 'undefined';"):
            self.open()
        script = "core.endEpisode(0);"
        if seed is not None:
            script += f"Math.seedrandom({json.dumps(str(seed))});"
        script += "core.setDataMode('train'); core.startEpisodeReal(); return WOB_TASK_READY;"
        self.driver.execute_script(script)
        return self.state()

    def state(self) -> dict[str, Any]:
        """done, reward (time-scaled, MiniWoB's env reward), raw_reward, reason, utterance,
        url, the instrumentation token, mouse-up, key-up and mouse-move counts, and the last
        press."""
        return dict(self.driver.execute_script(STATE_JS))

    def settle(self, ups: int, keyups: int, frame: bool, timeout_s: float,
               at: tuple[int, int, bool] | None = None, mark: bool = False
               ) -> dict[str, Any]:
        """The state once the page has seen ``ups`` mouse-ups and ``keyups`` key-ups in all
        and, with ``at`` = (x, y, moved), a mouse move to page pixel (x, y) if ``moved`` and
        the hover state there applied (or navigated, or ``timeout_s`` passed). With
        ``frame``: with ``mark``, answered at once after giving the frame mark the colour
        :meth:`mark_rgb` then returns (the page's next frame holds it and the response to
        the input: wait for it on the screen with :func:`wait_mark`); without, answered
        after two animation frames."""
        colour = None
        if frame and mark:
            self.mark = self.mark % 511 + 1
            colour = "rgb({}, {}, {})".format(*self.mark_rgb())
        return dict(self.run_async(SETTLE_JS, ups, keyups, self._token, frame,
                                   int(timeout_s * 1000), list(at) if at is not None else None,
                                   colour))

    def run_async(self, script: str, *args: Any) -> Any:
        """Run ``script`` as Selenium's ``execute_async_script`` would (``arguments``: the
        JSON ``args`` then the callback that answers), but as one DevTools
        ``Runtime.evaluate`` awaiting a promise: one hop fewer in chromedriver (about 1.5 ms
        of a 4 ms round trip here). RuntimeError if the script throws."""
        expression = ("new Promise(function (done) { (function () {\n" + script
                      + "\n}).apply(null, " + json.dumps(list(args)) + ".concat([done])); })")
        out = self.driver.execute_cdp_cmd("Runtime.evaluate", {
            "expression": expression, "awaitPromise": True, "returnByValue": True})
        if "exceptionDetails" in out:
            detail = out["exceptionDetails"]
            text = (detail.get("exception") or {}).get("description") or detail.get("text")
            raise RuntimeError(f"page script failed: {str(text).splitlines()[0]}")
        return out["result"].get("value")

    def mark_rgb(self) -> tuple[int, int, int]:
        """The frame mark's colour after the last :meth:`settle` with ``mark``."""
        v = self.mark
        return 248 + (v >> 6 & 7), 248 + (v >> 3 & 7), 248 + (v & 7)

    def elements(self, selector: str) -> list[dict[str, Any]]:
        """Visible elements matching a CSS ``selector``: tag, id, class, text, value, focus,
        bbox [left, top, width, height] and ``point``, an uncovered point of the element
        (None if it is covered everywhere sampled), in page pixels."""
        return list(self.driver.execute_script(ELEMENTS_JS, selector))

    @property
    def token(self) -> int:
        return self._token


def wait_mark(sct: Any, x: int, y: int, rgb: tuple[int, int, int], timeout_s: float) -> bool:
    """Poll the X screen's pixel (x, y) through the ``mss`` grabber ``sct`` until it shows
    ``rgb`` (True) or ``timeout_s`` passed (False)."""
    want = bytes((rgb[2], rgb[1], rgb[0]))  # mss gives BGRA
    region = {"left": x, "top": y, "width": 1, "height": 1}
    deadline = time.monotonic() + timeout_s
    while True:
        if bytes(sct.grab(region).bgra[:3]) == want:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.0005)
