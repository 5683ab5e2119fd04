"""Step rate of ``dat-runtime run`` with the dashboard recording (``--rerun save``) against without.

    python bench/bench_dashboard.py [--steps T]

Runs the paper example twice, alternating, and prints the slowest agent's steady step rate for
``--rerun off`` and ``--rerun save FILE.rrd``, and their ratio (target ≥ 0.9).  The dashboard lives
in the monitor, so the agents' loop only pays for the monitor's CPU.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    off, save = [], []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for k in range(args.repeat):
            off.append(rate(args.steps, "off", tmp, f"off{k}"))
            save.append(rate(args.steps, f"save {tmp / f'r{k}.rrd'}", tmp, f"save{k}"))
    a, b = statistics.median(off), statistics.median(save)
    print(f"--rerun off : {a:.0f} steps/s (runs: {', '.join(f'{v:.0f}' for v in off)})")
    print(f"--rerun save: {b:.0f} steps/s (runs: {', '.join(f'{v:.0f}' for v in save)})")
    print(f"ratio save/off: {b / a:.2f} (target ≥ 0.9)")


if __name__ == "__main__":
    main()
