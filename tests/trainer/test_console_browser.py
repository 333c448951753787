"""The host's web console in headless Chromium: live figures from a real `pinfactory serve`
and the device run loop, a two-unit graph wired and deployed through the page (after the
engine refused a cycle), a screenshot, and the token check (the one-time URL's cookie)."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import time
from pathlib import Path

import httpx
import pytest

from tests.trainer.host_support import running_host
from trainer.services.host_daemon import control

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
DOC_IMAGE = Path(__file__).parents[2] / "docs" / "img" / "console.png"
pytestmark = pytest.mark.skipif(not (os.path.exists(CHROMIUM) and os.path.exists(DRIVER)),
                                reason="needs Debian's chromium and chromium-driver")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def host(tmp_path):
    from trainer.library.training import TrainConfig, train

    run = tmp_path / "run"
    train(TrainConfig(steps=128, out=str(run), n_envs=2, progress=False, tensorboard=True))
    state = tmp_path / "state"
    with running_host(state, "--watch", str(run)) as ready:
        yield state, ready, run


@pytest.fixture()
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1400"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()


def _cell(driver, table: str, cls: str) -> str:
    cells = driver.find_elements("css selector", f"#{table} tbody td.{cls}")
    return cells[0].text if cells else ""


def _until(cond, timeout: float = 30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            value = cond()
        except Exception:  # noqa: BLE001 (an element mid-redraw)
            value = None
        if value:
            return value
        time.sleep(0.2)
    return None


def test_console_live_figures_wiring_deploy_and_token(host, browser, tmp_path):
    from selenium.webdriver.support.ui import Select

    state, ready, run = host
    base, token = ready["console"], ready["token"]
    port = _free_port()
    control.request(state, "deploy", wiring={"name": "fleet", "nodes": [
        {"id": "server", "module": "policy-server",
         "params": {"target": str(run), "mode": "server-only", "port": port}},
        {"id": "pi", "module": "emulated-device", "params": {"port": port, "device_id": "pi-0"}},
    ], "links": []})

    # a request without the token, or with a wrong one, is refused; reads too; the token
    # goes in the Authorization header (or the page's cookie), never in an API query string
    assert httpx.get(base + "api/status").status_code == 401
    assert httpx.post(base + "api/graph/deploy", json={"nodes": []}).status_code == 401
    assert httpx.get(base + "api/metrics", headers={"Authorization": "Bearer nope"}
                     ).status_code == 401
    bearer = {"Authorization": f"Bearer {token}"}
    assert httpx.get(base + "api/status", headers=bearer).status_code == 200
    assert httpx.get(base + "api/status", params={"token": token}).status_code == 401
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    ws_url = base.replace("http://", "ws://") + "ws"
    with connect(ws_url, open_timeout=10) as ws, pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=10)
    assert closed.value.rcvd.code == 4401 and "token" in closed.value.rcvd.reason
    with connect(ws_url, additional_headers=bearer, open_timeout=10) as ws:
        assert "services" in json.loads(ws.recv(timeout=10))["status"]

    browser.get(f"{base}?token=nope")  # the page says so, and shows no data
    assert _until(lambda: "token refused" in browser.find_element("id", "conn").text, 15)
    assert not browser.find_elements("css selector", "#devices-table tbody tr")
    assert "nope" not in browser.current_url  # taken out of the address bar and the history
    # the one-time URL: an HttpOnly, SameSite=Strict cookie, and the token out of the URL
    browser.get(f"{base}?token={token}")
    assert _until(lambda: browser.current_url == base, 10), browser.current_url
    cookie = browser.get_cookie("pinfactory_console")
    assert cookie and cookie["httpOnly"] and cookie["sameSite"] == "Strict", cookie
    assert token not in cookie["value"]
    assert _until(lambda: browser.find_element("id", "conn").text == "live", 15), \
        browser.find_element("id", "conn").text
    # live figures: the device's decision count and the server's request count keep growing
    first = _until(lambda: int(_cell(browser, "devices-table", "decisions") or 0) > 0 and
                   int(_cell(browser, "devices-table", "decisions")), 60)
    assert first, browser.find_element("id", "conn").text
    later = _until(lambda: int(_cell(browser, "devices-table", "decisions")) > first and
                   int(_cell(browser, "devices-table", "decisions")), 15)
    assert later and later > first
    assert _cell(browser, "devices-table", "name") == "pi-0"
    # the device may start on its fallback before the server listens, then connects
    assert _until(lambda: _cell(browser, "devices-table", "connected") == "yes", 30)
    assert float(_cell(browser, "devices-table", "dps")) > 0
    # what the device sees: its latest frame (the emulated display's pattern), the action sent
    width = _until(lambda: browser.execute_script(
        "const i = document.querySelector('#device-view img');"
        "return i && i.complete && i.naturalWidth"), 20)
    assert width and 0 < width <= 160, width  # the emulated display's width, at most 160
    caption = browser.find_element("css selector", "#device-view figcaption").text
    assert caption.startswith("what pi-0 sees (red: the crop it encodes); last action sent: ")
    assert httpx.get(base + "api/thumbnail/pi-0").status_code == 401
    shot_png = httpx.get(base + "api/thumbnail/pi-0", headers=bearer)
    assert shot_png.status_code == 200 and shot_png.content[:4] == b"\x89PNG"
    assert httpx.get(base + "api/thumbnail/nobody", headers=bearer).status_code == 404
    assert float(_cell(browser, "devices-table", "p95")) > 0
    assert _until(lambda: int(_cell(browser, "servers-table", "requests") or 0) > 0, 15)
    # the server by its service and the run it serves, not by its metrics file
    assert _cell(browser, "servers-table", "name") == f"server: {run.name}"
    # the charts have axes: a time axis ending now, round ticks on y
    chart = browser.find_element("id", "chart-devices")
    x_ticks = _until(lambda: chart.get_attribute("data-x-ticks"), 15)
    assert x_ticks and re.fullmatch(r"((-[\d.]+ s|now) ?)+", x_ticks), x_ticks
    assert len(set(x_ticks.split(" s"))) == len(x_ticks.split(" s")), x_ticks  # none twice
    y_ticks = chart.get_attribute("data-y-ticks").split()
    assert len(y_ticks) >= 2 and y_ticks[0] == "0", y_ticks
    assert browser.execute_script(
        "return [fmtNum(0.0012), fmtNum(0.5), fmtNum(1234.5), fmtNum(0), niceTicks(0, 97, 4)]"
    ) == ["0.0012", "0.5", "1,235", "0", [0, 20, 40, 60, 80]]

    # training curves from the run's TensorBoard events
    browser.find_element("css selector", "#tabs button[data-page=training]").click()
    assert _until(lambda: browser.find_elements("css selector", "canvas.training-chart"), 20), \
        browser.find_element("id", "training-info").text

    # the graph page: env + manager + stabiliser; a cycle first, which the engine refuses
    browser.find_element("css selector", "#tabs button[data-page=graph]").click()

    def add(module: str, node_id: str) -> None:
        Select(browser.find_element("id", "module-select")).select_by_value(module)
        box = browser.find_element("id", "node-id")
        box.clear()
        box.send_keys(node_id)
        browser.find_element("id", "add-node").click()

    def link(src: str, dst: str) -> None:
        Select(browser.find_element("id", "link-from")).select_by_value(src)
        Select(browser.find_element("id", "link-to")).select_by_value(dst)
        browser.find_element("id", "add-link").click()

    assert _until(lambda: browser.find_elements("css selector", "#module-select option"))
    add("cartpole", "env")
    add("manager", "manager")
    add("stabiliser", "stab")
    link("env.observation", "manager.observation")
    link("manager.action", "env.action")
    link("manager.calls", "stab.called")
    link("stab.calls", "manager.called")
    browser.find_element("id", "validate").click()
    msg = browser.find_element("id", "graph-message")
    assert _until(lambda: "cycle" in msg.text), msg.text
    assert "max_depth is unset" in msg.text and msg.get_attribute("class") == "error"
    browser.find_element("css selector",
                         "li.link[data-link='stab.calls>manager.called'] button").click()
    browser.find_element("id", "validate").click()
    assert _until(lambda: msg.text.startswith("valid")), msg.text
    assert "root manager" in msg.text
    browser.find_element("id", "deploy").click()
    assert _until(lambda: msg.text.startswith("deployed graph")), msg.text

    def graph_running():
        services = {s["name"]: s for s in control.request(state, "status")["services"]}
        return all(services.get(n, {}).get("state") == "running" for n in ("graph", "env"))

    assert _until(graph_running, 30)
    graph_shot = tmp_path / "console-graph.png"
    assert browser.save_screenshot(str(graph_shot))
    browser.find_element("css selector", "#tabs button[data-page=live]").click()
    info = _until(lambda: browser.find_element("id", "trace-info").text, 30)
    assert info and info.startswith("graph:"), info
    assert _until(lambda: browser.find_elements("css selector", "#links-table tbody tr"), 15)
    time.sleep(1.0)  # one more push, so the screenshot has the graph's figures
    shot = tmp_path / "console.png"
    assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    if os.environ.get("PINFACTORY_UPDATE_DOC_IMAGES") == "1":  # refresh the doc's pictures
        DOC_IMAGE.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, DOC_IMAGE)
        shutil.copy(graph_shot, DOC_IMAGE.with_name("console-graph.png"))
