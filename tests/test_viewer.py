"""The live viewer in a real browser: a server with ``--viewer``, a paired session driven
from Python, and the page opened in headless Chromium (Debian's ``chromium``), driven over
the DevTools protocol. The page must list the session, receive its events and redraw
its frames as the session steps; a screenshot is kept in ``target/test-artifacts/``.

Without Chromium the test is skipped, unless ``GATS_REQUIRE_BROWSER=1`` (CI) makes that a
failure."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import gats_client
from conftest import ROOT, Server, free_port, start_server, stop_server

ARTIFACTS = ROOT / "target" / "test-artifacts"


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("GATS_REQUIRE_BROWSER") == "1":
        pytest.fail("no chromium on PATH (scripts/setup installs Debian's chromium)")
    pytest.skip("no chromium on PATH (scripts/setup installs Debian's chromium)")


class DevTools:
    """The smallest DevTools protocol client: one page, calls answered in order."""

    def __init__(self, ws_url: str) -> None:
        import websocket  # websocket-client

        self.ws = websocket.create_connection(ws_url, timeout=20, suppress_origin=True)
        self.next_id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg["result"]
                return result

    def eval(self, expression: str) -> Any:
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 20.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.eval(expression)
            if value:
                return value
            time.sleep(0.2)
        raise AssertionError(f"the page never had {expression}")


@pytest.fixture(scope="module")
def viewer_server() -> Iterator[Server]:
    s = start_server("--model", "emulator", "--viewer", "127.0.0.1:0")
    yield s
    stop_server(s)


@pytest.fixture()
def browser() -> Iterator[DevTools]:
    exe = chromium()
    port = free_port()
    profile = tempfile.mkdtemp(prefix="gats-chromium-")
    proc = subprocess.Popen(
        [
            exe,
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            f"--remote-debugging-port={port}",
            "--remote-allow-origins=*",
            f"--user-data-dir={profile}",
            "--window-size=1280,900",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        pages: list[dict[str, Any]] = []
        while time.monotonic() < deadline and not pages:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
            except OSError:
                time.sleep(0.3)
        assert pages, "chromium did not open its DevTools port"
        tools = DevTools(pages[0]["webSocketDebuggerUrl"])
        yield tools
        tools.ws.close()
    finally:
        proc.kill()
        proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)


def viewer_url(server: Server) -> str:
    lines = [line for line in server.banner if line.startswith("gats-serve viewer: ")]
    assert lines, f"no viewer line in {server.banner}"
    return lines[0].removeprefix("gats-serve viewer: ")


def test_the_page_shows_a_paired_session_live(viewer_server: Server, browser: DevTools) -> None:
    url = viewer_url(viewer_server)
    kw: dict[str, Any] = {"endpoint": viewer_server.endpoint, "namespace": viewer_server.namespace}
    env = gats_client.PairedPongEnv(repeat_action_probability=0.0, **kw)
    stop = threading.Event()
    stepped = [0]

    def drive() -> None:
        env.reset(seed=5)
        actions = [2, 2, 2, 3, 3, 3, 0]
        while not stop.is_set() and stepped[0] < 2000:
            _, _, term, trunc, _ = env.step(actions[stepped[0] % len(actions)])
            stepped[0] += 1
            if term or trunc:
                env.reset()
            time.sleep(0.02)

    driver = threading.Thread(target=drive, daemon=True)
    try:
        browser.call("Page.enable")
        browser.call("Page.navigate", url=f"{url}?env={env.env_id}")
        # The page lists the session and opens its stream before the agent plays.
        browser.wait_for(f"document.querySelector('tr[data-env=\"{env.env_id}\"]') !== null")
        browser.wait_for("!document.getElementById('view').hidden")
        time.sleep(0.5)
        driver.start()
        browser.wait_for("Number(document.getElementById('event-count').textContent) >= 20")
        first = int(browser.eval("Number(document.getElementById('last-seq').textContent)"))
        frame_sum = """(() => { const c = document.getElementById('%s');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i]; return [c.width, s]; })()"""
        real_before = browser.eval(frame_sum % "real")
        time.sleep(1.5)
        later = int(browser.eval("Number(document.getElementById('last-seq').textContent)"))
        assert later > first, "the page stopped receiving events"
        real_after = browser.eval(frame_sum % "real")
        dream_after = browser.eval(frame_sum % "dream")
        assert real_after[0] == 84 and dream_after[0] == 84
        assert real_after[1] > 0 and dream_after[1] > 0, "blank frames"
        assert real_after != real_before, "the real frame did not change as the game moved"
        assert browser.eval("document.getElementById('missed').textContent") == "0"
        # Pause freezes the view while events keep arriving; resume catches up.
        browser.eval("document.getElementById('pause').click()")
        frozen = browser.eval(frame_sum % "real")
        time.sleep(1.0)
        assert browser.eval(frame_sum % "real") == frozen
        browser.eval("document.getElementById('pause').click()")
        # Resync goes through the server: the page says so.
        browser.eval("document.getElementById('resync').click()")
        browser.wait_for("document.getElementById('message').textContent === 'resynced'")
        shot = browser.call("Page.captureScreenshot", format="png")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        path = Path(ARTIFACTS / "viewer.png")
        path.write_bytes(base64.b64decode(shot["data"]))
        assert path.stat().st_size > 10_000
    finally:
        stop.set()
        if driver.is_alive():
            driver.join(timeout=10)
        env.close()
