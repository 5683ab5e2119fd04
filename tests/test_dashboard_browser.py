"""The served web viewer, opened in a real headless Chromium over the DevTools protocol.

The test asserts the data was drawn: the screenshot of a served run has pixels of each agent's
series colour (the colours the sink sets) spread across the plot panels, where the screenshot of
the same dashboard with an empty recording has none; and the page threw no exception and logged
no panic.  Both screenshots are kept under ``artifacts/`` (CI keeps them).  CI installs Debian's
chromium (.ci/run); elsewhere the test is skipped when no chromium is installed.
"""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.dashboard.sink import agent_colors

from .helpers import require, start

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"

pytestmark = pytest.mark.slow

# The paper example's dashboard with nothing logged but what the sink logs when it opens: the
# control screenshot.  Prints the viewer's URL, serves until SIGINT.
EMPTY_DASHBOARD = """
import time
from dat_runtime import config
from dat_runtime.dashboard.sink import RerunSink, parse_target
sink = RerunSink(config.resolve(config.load(None, [])), 0.5, 1.0, parse_target("serve 127.0.0.1"))
print("serving " + sink.url, flush=True)
try:
    time.sleep(600)
except KeyboardInterrupt:
    pass
finally:
    sink.stop_viewer()
"""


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
        self.events: list[dict] = []  # the notifications received so far

    def call(self, method: str, **params):
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if "method" in msg:
                self.events.append(msg)
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def close(self) -> None:
        self._ws.close()


def _image(png: bytes) -> np.ndarray:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    return (img * 255).round().astype(np.int16)


def _distinct_colours(img: np.ndarray) -> int:
    q = img.reshape(-1, 3)
    return len(np.unique(q[:: max(1, len(q) // 200_000)], axis=0))


def _of_colour(img: np.ndarray, rgb: np.ndarray, tol: int = 12) -> np.ndarray:
    """Where the image has colour ``rgb`` (each channel within ``tol``)."""
    return (np.abs(img - rgb.astype(np.int16)) <= tol).all(axis=-1)


def _series_pixels(img: np.ndarray, control: np.ndarray) -> list[tuple[int, int]]:
    """Per agent colour: how many pixels of it the image has where the control has none of it,
    and how wide (in pixels) the columns holding them spread."""
    found = []
    for rgb in agent_colors(4):
        new = _of_colour(img, rgb) & ~_of_colour(control, rgb)
        cols = np.flatnonzero(new.any(axis=0))
        found.append((int(new.sum()), int(cols[-1] - cols[0]) if cols.size else 0))
    return found


def _drawn(found: list[tuple[int, int]]) -> bool:
    """Every agent's series is drawn: lines of its colour across a plot (a legend's swatch is a
    few pixels wide, a plot is hundreds)."""
    return all(count >= 100 and spread >= 300 for count, spread in found)


def _viewer_url(proc: subprocess.Popen[str], deadline: float) -> str:
    while time.monotonic() < deadline:
        line = proc.stderr.readline() if proc.stdout is None else proc.stdout.readline()
        m = re.search(r"serving (http://127\.0\.0\.1:\d+/\S*)", line)
        if m:
            return m.group(1)
        if not line and proc.poll() is not None:
            break
    raise AssertionError("no viewer URL was printed")


def _show(url: str, profile: Path, ready, wait_s: float = 120) -> tuple[np.ndarray, bytes, list]:
    """Open ``url`` in headless Chromium; screenshots every 5 s until ``ready(image)`` (or
    ``wait_s``), then one more after 5 s for the drawing to settle.  Returns that image, its PNG
    and the page's DevTools notifications."""
    port = _free_port()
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
            f"--user-data-dir={profile}",
            f"--remote-debugging-port={port}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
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
            tools.call("Runtime.enable")  # exceptions and console messages come as events
            tools.call("Page.navigate", url=url)

            def shot() -> tuple[np.ndarray, bytes]:
                png = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
                return _image(png), png

            # the wasm viewer loads, connects to the gRPC proxy and draws (SwiftShader is slow)
            end = time.monotonic() + wait_s
            while time.monotonic() < end:
                time.sleep(5)
                img, png = shot()
                if ready(img):
                    break
            time.sleep(5)
            img, png = shot()
            return img, png, list(tools.events)
        finally:
            tools.close()
    finally:
        browser.kill()
        browser.wait(10)


def _problems(events: list[dict]) -> list[str]:
    """Exceptions the page threw and panics it logged."""
    out = []
    for e in events:
        if e["method"] == "Runtime.exceptionThrown":
            out.append(json.dumps(e["params"]["exceptionDetails"])[:300])
        elif e["method"] == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", "")) for a in e["params"].get("args", []))
            if "panic" in text.lower():
                out.append(text[:300])
    return out


def _stop_serving(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_the_served_dashboard_is_drawn_in_headless_chromium(tmp_path: Path) -> None:
    require(CHROMIUM is not None, "chromium (.ci/run installs Debian's chromium)")
    ARTIFACTS.mkdir(exist_ok=True)
    empty = subprocess.Popen(
        [sys.executable, "-c", EMPTY_DASHBOARD],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = _viewer_url(empty, time.monotonic() + 90)
        # the viewer's chrome drawn (hundreds of colours), then settled
        control, png, events = _show(url, tmp_path / "c", lambda img: _distinct_colours(img) > 500)
    finally:
        _stop_serving(empty)
    (ARTIFACTS / "dashboard-empty.png").write_bytes(png)
    assert _distinct_colours(control) > 500, "the empty dashboard was not drawn"
    assert _problems(events) == []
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
        stdout=subprocess.DEVNULL,  # the URL comes on stderr
    )
    try:
        url = _viewer_url(sim, time.monotonic() + 90)
        img, png, events = _show(url, tmp_path / "d", lambda i: _drawn(_series_pixels(i, control)))
    finally:
        _stop_serving(sim)
    (ARTIFACTS / "dashboard.png").write_bytes(png)
    found = _series_pixels(img, control)
    assert _drawn(found), f"(pixels, spread) per agent colour beyond the empty dashboard: {found}"
    assert _problems(events) == []
