"""The console against a browser's attacks (issue 27, finding 6), on a real daemon's console.

Each test sends what a hostile page or a careless link would make a browser send, to the
console of a real `pinfactory host start` on loopback: a cross-site ``text/plain`` form post
carrying ``?token=`` (which the console used to run), a DNS-rebound ``Host``, the token in an
API query string after the cookie flow, a websocket without a token (which used to get an
HTTP 403 and the page then retried forever) and one opened from another site's page.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from tests.trainer.host_support import running_host

STATIC = Path(__file__).parents[2] / "trainer" / "services" / "console" / "static"
WIRING = {"name": "g", "nodes": [{"id": "env", "module": "cartpole"},
                                 {"id": "boss", "module": "manager"}],
          "links": [{"from": "env.observation", "to": "boss.observation"},
                    {"from": "boss.action", "to": "env.action"}]}


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    """A real daemon's console on a free loopback port: its URL, port and token."""
    state = tmp_path_factory.mktemp("host") / "state"
    with running_host(state) as ready:
        url = ready["console"]
        yield {"url": url, "token": ready["token"], "port": int(url.rstrip("/").rsplit(":", 1)[1])}


def _bearer(c: dict) -> dict[str, str]:
    return {"Authorization": f"Bearer {c['token']}"}


def test_a_cross_site_text_plain_post_with_the_token_in_the_url_is_refused(console):
    # what <form enctype="text/plain" action="http://127.0.0.1:PORT/api/graph/validate?token=T">
    # on another site makes a browser send: no preflight, Origin of the attacker
    r = httpx.post(console["url"] + "api/graph/validate", params={"token": console["token"]},
                   content=json.dumps(WIRING),
                   headers={"Content-Type": "text/plain", "Origin": "http://evil.example",
                            "Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403, r.text
    error = r.json()["error"]
    assert "Origin 'http://evil.example'" in error and "\n" not in error
    # a page on another port of the same machine is another origin, though the same site
    r = httpx.post(console["url"] + "api/graph/validate", content=json.dumps(WIRING),
                   headers={**_bearer(console), "Content-Type": "text/plain",
                            "Origin": "http://127.0.0.1:1"})
    assert r.status_code == 403 and "Origin 'http://127.0.0.1:1'" in r.json()["error"]


def test_the_console_s_own_page_and_non_browser_clients_may_post(console):
    own = f"http://127.0.0.1:{console['port']}"
    r = httpx.post(console["url"] + "api/graph/validate", json=WIRING,
                   headers={**_bearer(console), "Origin": own, "Sec-Fetch-Site": "same-origin"})
    assert r.status_code == 200 and r.json()["ok"], r.text
    r = httpx.post(console["url"] + "api/graph/validate", json=WIRING, headers=_bearer(console))
    assert r.status_code == 200, r.text  # curl, httpx: no Origin, the token in the header


def test_a_dns_rebound_host_is_refused(console):
    # evil.example resolving to 127.0.0.1: the browser sends Host: evil.example:PORT
    rebound = {**_bearer(console), "Host": f"evil.example:{console['port']}"}
    r = httpx.get(console["url"] + "api/status", headers=rebound)
    assert r.status_code == 403, r.text
    assert "Host 'evil.example:" in r.json()["error"]
    r = httpx.get(console["url"], headers={"Host": f"evil.example:{console['port']}"})
    assert r.status_code == 403
    for name in ("127.0.0.1", "localhost"):
        r = httpx.get(console["url"] + "api/status",
                      headers={**_bearer(console), "Host": f"{name}:{console['port']}"})
        assert r.status_code == 200, (name, r.text)


def test_the_one_time_url_sets_a_strict_cookie_and_query_tokens_are_refused(console):
    with httpx.Client(base_url=console["url"]) as client:
        r = client.get("/", params={"token": console["token"]})
        assert r.status_code == 303 and r.headers["location"] == "/"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
        assert console["token"] not in cookie
        assert client.get("/api/status").status_code == 200  # the cookie alone
        r = client.get("/api/status", params={"token": console["token"]})
        assert r.status_code == 401, r.text
        assert "not accepted in a URL" in r.json()["error"]
    # and without the cookie, as before the flow
    r = httpx.get(console["url"] + "api/status", params={"token": console["token"]})
    assert r.status_code == 401
    # a wrong one-time token sets nothing
    r = httpx.get(console["url"], params={"token": "nope"})
    assert r.status_code == 200 and "set-cookie" not in r.headers
    r = httpx.get(console["url"] + "api/status", cookies={"pinfactory_console": "forged"})
    assert r.status_code == 401 and "cookie" in r.json()["error"]


def test_a_websocket_without_a_token_is_closed_4401_with_a_reason(console):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    ws_url = console["url"].replace("http://", "ws://") + "ws"
    for url in (ws_url, f"{ws_url}?token={console['token']}"):
        with connect(url, open_timeout=10) as ws, pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401, url
        assert "token" in closed.value.rcvd.reason
    with connect(ws_url, additional_headers=_bearer(console), open_timeout=10) as ws:
        assert "services" in json.loads(ws.recv(timeout=10))["status"]


def test_a_websocket_from_another_site_is_refused_with_403(console):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    ws_url = console["url"].replace("http://", "ws://") + "ws"
    with pytest.raises(InvalidStatus) as refused:
        connect(ws_url, origin="http://evil.example", additional_headers=_bearer(console),
                open_timeout=10).close()
    assert refused.value.response.status_code == 403
    assert b"Origin 'http://evil.example'" in refused.value.response.body
    own = f"http://127.0.0.1:{console['port']}"
    with connect(ws_url, origin=own, additional_headers=_bearer(console), open_timeout=10) as ws:
        assert "status" in json.loads(ws.recv(timeout=10))


def test_the_page_stops_retrying_on_4401_and_sends_no_token_itself():
    js = (STATIC / "console.js").read_text()
    assert "UNAUTHORISED = 4401" in js and "e.code === UNAUTHORISED" in js
    assert "/ws?token" not in js and "Authorization" not in js and "sessionStorage" not in js
