"""Headless Chromium over the DevTools protocol, to look at the served Rerun web viewer: used by
tests/test_dashboard_browser.py and bench/bench_dashboard.py."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import signal
import subprocess
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DevTools:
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


def image(png: bytes) -> np.ndarray:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]
    return (img * 255).round().astype(np.int16)


def distinct_colours(img: np.ndarray) -> int:
    q = img.reshape(-1, 3)
    return len(np.unique(q[:: max(1, len(q) // 200_000)], axis=0))


def of_colour(img: np.ndarray, rgb: np.ndarray, tol: int = 12) -> np.ndarray:
    """Where the image has colour ``rgb`` (each channel within ``tol``)."""
    return (np.abs(img - rgb.astype(np.int16)) <= tol).all(axis=-1)


def colour_spread(
    img: np.ndarray, control: np.ndarray, colours: np.ndarray
) -> list[tuple[int, int]]:
    """Per colour: how many pixels of it the image has where the control has none of it, and how
    wide (in pixels) the columns holding them spread."""
    found = []
    for rgb in np.asarray(colours):
        new = of_colour(img, rgb) & ~of_colour(control, rgb)
        cols = np.flatnonzero(new.any(axis=0))
        found.append((int(new.sum()), int(cols[-1] - cols[0]) if cols.size else 0))
    return found


def drawn(found: list[tuple[int, int]], spread: int = 300) -> bool:
    """Every colour's series is drawn: lines of it across a plot (a legend's swatch is a few
    pixels wide, a plot is hundreds)."""
    return all(count >= 100 and width >= spread for count, width in found)


def viewer_url(proc: subprocess.Popen[str], deadline: float) -> str:
    """The viewer URL a serving process prints (``serving http://…``)."""
    while time.monotonic() < deadline:
        line = proc.stderr.readline() if proc.stdout is None else proc.stdout.readline()
        m = re.search(r"serving (http://127\.0\.0\.1:\d+/\S*)", line)
        if m:
            return m.group(1)
        if not line and proc.poll() is not None:
            break
    raise AssertionError("no viewer URL was printed")


@dataclass
class Shown:
    """What :func:`show` saw: the last screenshot (an image and its PNG), the page's DevTools
    notifications, and the seconds from the page's navigation to the first screenshot that was
    ready (None: none was)."""

    img: np.ndarray
    png: bytes
    events: list[dict]
    ready_s: float | None


def show(
    url: str,
    profile: Path,
    ready: Callable[[np.ndarray], bool],
    wait_s: float = 120,
    poll_s: float = 5,
) -> Shown:
    """Open ``url`` in headless Chromium; a screenshot every ``poll_s`` until ``ready(image)``
    (or ``wait_s``), then one more after 5 s for the drawing to settle."""
    port = free_port()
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
        tools = DevTools(pages[0]["webSocketDebuggerUrl"])
        try:
            tools.call("Page.enable")
            tools.call("Runtime.enable")  # exceptions and console messages come as events
            t0 = time.monotonic()
            tools.call("Page.navigate", url=url)

            def shot() -> tuple[np.ndarray, bytes]:
                png = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
                return image(png), png

            # the wasm viewer loads, connects to the gRPC proxy and draws (SwiftShader is slow)
            end = time.monotonic() + wait_s
            ready_s = None
            while time.monotonic() < end:
                time.sleep(poll_s)
                img, png = shot()
                if ready(img):
                    ready_s = time.monotonic() - t0
                    break
            time.sleep(5)
            img, png = shot()
            return Shown(img, png, list(tools.events), ready_s)
        finally:
            tools.close()
    finally:
        browser.kill()
        browser.wait(10)


def problems(events: list[dict]) -> list[str]:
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


def stop_serving(proc: subprocess.Popen[str]) -> None:
    """Ctrl-C a serving process (it stops its viewer), killed if it does not end in 30 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
