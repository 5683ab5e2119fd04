"""The dashboard's costs: the step rate of ``dat-runtime run`` with the recording on, and the time
the web viewer takes to draw a 1,000-agent recording.

    python bench/bench_dashboard.py [--steps T]     # the step rate, --rerun save against off
    python bench/bench_dashboard.py --render        # the viewer's drawing time, N = 4 and 1,000

The step rate: the paper example run twice, alternating, with the slowest agent's steady step rate
for ``--rerun off`` and ``--rerun save FILE.rrd``, and their ratio (target ≥ 0.9).  The dashboard
lives in the monitor, so the agents' loop only pays for the monitor's CPU.

``--render``: ``simulate --rerun serve`` of the paper example (N = 4, the per-agent view) and of
a 1,000-agent geometric graph (the aggregate view), each opened in headless Chromium (software
rendering, as in tests/test_dashboard_browser.py), ``--repeat`` times alternating.  The time is
from the page's navigation to the first screenshot (one every ``--poll`` s) in which every plot
panel's series is drawn across it: each agent's colour at N = 4, each aggregate's median at
N = 1,000.  The recording is in the viewer's server before the page opens.  The load average is
printed with the figures: the machine's other work slows the software renderer.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_AGENT = re.compile(r"agent (\d+): (\d+) steps at ([\d.]+) steps/s")


def rate(steps: int, rerun: str, tmp: Path, tag: str) -> float:
    cmd = [
        sys.executable,
        "-m",
        "dat_runtime",
        "run",
        "--steps",
        str(steps),
        "--out",
        str(tmp / tag),
        "--rerun",
        rerun,
        "--all-stages",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if res.returncode != 0:
        raise RuntimeError(res.stderr)
    return min(float(m.group(3)) for m in _AGENT.finditer(res.stderr))


def step_rates(steps: int, repeat: int) -> None:
    off, save = [], []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for k in range(repeat):
            off.append(rate(steps, "off", tmp, f"off{k}"))
            save.append(rate(steps, f"save {tmp / f'r{k}.rrd'}", tmp, f"save{k}"))
    a, b = statistics.median(off), statistics.median(save)
    print(f"--rerun off : {a:.0f} steps/s (runs: {', '.join(f'{v:.0f}' for v in off)})")
    print(f"--rerun save: {b:.0f} steps/s (runs: {', '.join(f'{v:.0f}' for v in save)})")
    print(f"ratio save/off: {b / a:.2f} (target ≥ 0.9)")


def render_time(args: list[str], colours, spread: int, poll_s: float, tmp: Path) -> float | None:
    """Seconds from navigation until every colour in ``colours`` is drawn (None: not in 300 s)."""
    import numpy as np

    from tests.browser import colour_spread, drawn, show, stop_serving, viewer_url
    from tests.helpers import start

    sim = start(
        "simulate",
        *args,
        "--out",
        str(tmp / "s"),
        "--overwrite",
        "--rerun",
        "serve 127.0.0.1",
        stdout=subprocess.DEVNULL,
    )
    try:
        url = viewer_url(sim, time.monotonic() + 600)
        blank = np.zeros((1, 1, 3), dtype=np.int16)  # no control screenshot: every pixel counts

        def ready(img: np.ndarray) -> bool:
            return drawn(colour_spread(img, blank, colours), spread=spread)

        return show(url, tmp / f"profile{time.monotonic_ns()}", ready, 300, poll_s).ready_s
    finally:
        stop_serving(sim)


def render(repeat: int, poll_s: float) -> None:
    import numpy as np

    from dat_runtime.dashboard.sink import BAND_COLORS, agent_colors
    from tests.browser import CHROMIUM

    if CHROMIUM is None:
        sys.exit("error: --render needs chromium")
    cases = {
        "N = 4, per agent": (
            ["--trials", "1", "--steps", "300", "--all-stages"],
            agent_colors(4),
            300,
        ),
        "N = 1,000, aggregates": (
            [
                str(ROOT / "configs" / "geometric_10k.toml"),
                "--set",
                "graph.agents=1000",
                "--set",
                "graph.radius=0.07",
                "--trials",
                "1",
                "--steps",
                "300",
                "--all-stages",
            ],
            np.array([BAND_COLORS[m][2] for m in ("error", "x", "delivery", "injected drops")]),
            200,
        ),
    }
    times: dict[str, list[float | None]] = {name: [] for name in cases}
    loads = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(repeat):
            for name, (args, colours, spread) in cases.items():
                loads.append(os.getloadavg()[0])
                times[name].append(render_time(args, colours, spread, poll_s, Path(d) / f"{k}"))
    for name, ts in times.items():
        ok = [t for t in ts if t is not None]
        med = f"{statistics.median(ok):.1f} s" if ok else "not drawn in 300 s"
        runs = ", ".join("—" if t is None else f"{t:.1f}" for t in ts)
        print(f"viewer drawn, {name}: {med} (runs: {runs})")
    a, b = (times[n] for n in cases)
    if all(t is not None for t in a + b):
        print(f"ratio 1,000 / 4: {statistics.median(b) / statistics.median(a):.2f}")
    print(f"1-minute load average during the runs: {min(loads):.1f} to {max(loads):.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--render", action="store_true", help="the viewer's drawing time instead")
    ap.add_argument("--poll", type=float, default=1.0, help="seconds between screenshots")
    args = ap.parse_args()
    if args.render:
        render(args.repeat, args.poll)
    else:
        step_rates(args.steps, args.repeat)


if __name__ == "__main__":
    main()
