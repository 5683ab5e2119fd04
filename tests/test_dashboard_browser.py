"""The served web viewer, opened in a real headless Chromium over the DevTools protocol
(tests/browser.py).

The tests assert the data was drawn: the screenshot of a served simulation has pixels of each
series colour the sink sets (each agent's at N = 4; each aggregate's median at N = 1,000) spread
across the plot panels, where the screenshot of the same dashboard with an empty recording has
none; and the page threw no exception and logged no panic.  The screenshots are kept under
``artifacts/`` (CI keeps them; docs/figures/dashboard.png is ``artifacts/dashboard.png``).  CI
installs Debian's chromium (.ci/run); elsewhere the tests are skipped when no chromium is
installed.  How long the viewer takes to draw is measured by bench/bench_dashboard.py.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.dashboard.sink import BAND_COLORS, agent_colors

from .browser import (
    CHROMIUM,
    colour_spread,
    distinct_colours,
    drawn,
    problems,
    show,
    stop_serving,
    viewer_url,
)
from .helpers import require, start

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
ROOT = Path(__file__).resolve().parents[1]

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

# the N = 1,000 recording: a geometric graph (configs/geometric_10k.toml at 1,000 agents)
GEOMETRIC_1000 = (
    str(ROOT / "configs" / "geometric_10k.toml"),
    "--set",
    "graph.agents=1000",
    "--set",
    "graph.radius=0.07",
)

# the medians of the error, of x and of the links' delivery and drops: one per plot panel
AGGREGATE_COLOURS = np.array(
    [BAND_COLORS[m][2] for m in ("error", "x", "delivery", "injected drops")]
)


@pytest.fixture(scope="module")
def control(tmp_path_factory: pytest.TempPathFactory) -> np.ndarray:
    """The empty dashboard's screenshot."""
    require(CHROMIUM is not None, "chromium (.ci/run installs Debian's chromium)")
    ARTIFACTS.mkdir(exist_ok=True)
    empty = subprocess.Popen(
        [sys.executable, "-c", EMPTY_DASHBOARD],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = viewer_url(empty, time.monotonic() + 90)
        # the viewer's chrome drawn (hundreds of colours), then settled
        seen = show(url, tmp_path_factory.mktemp("c"), lambda img: distinct_colours(img) > 500)
    finally:
        stop_serving(empty)
    (ARTIFACTS / "dashboard-empty.png").write_bytes(seen.png)
    assert distinct_colours(seen.img) > 500, "the empty dashboard was not drawn"
    assert problems(seen.events) == []
    return seen.img


def _serve_simulation(*args: str) -> subprocess.Popen[str]:
    return start(
        "simulate",
        *args,
        "--rerun",
        "serve 127.0.0.1",
        stdout=subprocess.DEVNULL,  # the URL comes on stderr
    )


def test_the_served_dashboard_is_drawn_in_headless_chromium(
    control: np.ndarray, tmp_path: Path
) -> None:
    sim = _serve_simulation(
        "--trials", "2", "--steps", "300", "--all-stages", "--out", str(tmp_path / "s")
    )
    colours = agent_colors(4)
    try:
        url = viewer_url(sim, time.monotonic() + 90)
        seen = show(url, tmp_path / "d", lambda i: drawn(colour_spread(i, control, colours)))
    finally:
        stop_serving(sim)
    (ARTIFACTS / "dashboard.png").write_bytes(seen.png)
    found = colour_spread(seen.img, control, colours)
    assert drawn(found), f"(pixels, spread) per agent colour beyond the empty dashboard: {found}"
    assert problems(seen.events) == []


def test_a_1000_agent_dashboard_is_drawn_in_headless_chromium(
    control: np.ndarray, tmp_path: Path
) -> None:
    """The aggregate view of N = 1,000 agents: every plot panel's median series is drawn."""
    sim = _serve_simulation(
        *GEOMETRIC_1000,
        "--trials",
        "1",
        "--steps",
        "300",
        "--all-stages",
        "--out",
        str(tmp_path / "s"),
    )
    try:
        url = viewer_url(sim, time.monotonic() + 300)
        seen = show(
            url,
            tmp_path / "d",
            lambda i: drawn(colour_spread(i, control, AGGREGATE_COLOURS), spread=200),
            wait_s=300,
        )
    finally:
        stop_serving(sim)
    (ARTIFACTS / "dashboard-1000.png").write_bytes(seen.png)
    found = colour_spread(seen.img, control, AGGREGATE_COLOURS)
    assert drawn(found, spread=200), f"(pixels, spread) per median colour: {found}"
    assert problems(seen.events) == []
