"""The served web viewer, opened in a real headless Chromium over the DevTools protocol.

The test asserts the dashboard was drawn: the page's screenshot has many distinct colours (the
plots' lines, not a blank, loading or error screen) and no crash text.  The screenshot is
kept under ``artifacts/`` (CI keeps it).  CI installs Debian's chromium (.ci/run); elsewhere the
test is skipped when no chromium is installed.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from .test_run import start

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"

pytestmark = pytest.mark.slow


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _DevTools:
    """A minimal Chrome DevTools protocol client over one page's websocket."""

    def __init__(self, ws_url: str) -> None:
        import websocket

        self._ws = websocket.create_connection(ws_url, timeout=60, suppress_origin=True)
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        self._ws.close()


def _distinct_colours(png: bytes) -> int:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    q = (img * 255).astype(np.uint8).reshape(-1, 3)
    return len(np.unique(q[:: max(1, len(q) // 200_000)], axis=0))


def test_the_served_dashboard_is_drawn_in_headless_chromium(tmp_path: Path) -> None:
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs Debian's chromium)")
        pytest.skip("no chromium here")
    sim = start(
        "simulate",
        "--trials",
        "2",
        "--steps",
        "300",
        "--all-stages",
        "--out",
        str(tmp_path / "s"),
        "--rerun",
        "serve 127.0.0.1",
    )
    port = _free_port()
    browser = None
    try:
        url = None
        deadline = time.monotonic() + 90
        while url is None and time.monotonic() < deadline:
            m = re.search(r"serving (http://127\.0\.0\.1:\d+/\S*)", sim.stderr.readline())
            url = m.group(1) if m else None
        assert url, "simulate printed no viewer URL"
        browser = subprocess.Popen(
            [
                CHROMIUM,
                "--headless=new",
                "--no-sandbox",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader",
                "--window-size=1600,1000",
                f"--user-data-dir={tmp_path / 'chromium'}",
                f"--remote-debugging-port={port}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        pages = None
        while pages is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
            except OSError:
                time.sleep(0.3)
        assert pages, "chromium's DevTools endpoint did not come up"
        tools = _DevTools(pages[0]["webSocketDebuggerUrl"])
        try:
            tools.call("Page.enable")
            tools.call("Page.navigate", url=url)
            # the wasm viewer loads, connects to the gRPC proxy and draws (SwiftShader is slow)
            colours, png, text = 0, b"", ""
            end = time.monotonic() + 90
            while time.monotonic() < end:
                time.sleep(5)
                png = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
                text = tools.call(
                    "Runtime.evaluate", expression="document.body.innerText", returnByValue=True
                )["result"].get("value", "")
                colours = _distinct_colours(png)
                if colours > 500 and "loading" not in text.lower():
                    time.sleep(5)  # let the series finish drawing
                    png = base64.b64decode(
                        tools.call("Page.captureScreenshot", format="png")["data"]
                    )
                    colours = _distinct_colours(png)
                    break
        finally:
            tools.close()
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "dashboard.png").write_bytes(png)
        assert colours > 500, f"the page looks blank or still loading ({colours} colours)"
        for bad in ("panic", "crash", "webgl is not supported", "failed to", "error"):
            assert bad not in text.lower(), f"the page says {bad!r}: {text[:300]!r}"
    finally:
        if browser is not None:
            browser.kill()
            browser.wait(10)
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
            try:
                sim.wait(30)
            except subprocess.TimeoutExpired:
                sim.kill()
