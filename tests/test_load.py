"""Load: 32 agent processes on one host, 5,000 lockstep steps (bounded; about three minutes here).

The run is as long as it is for the memory claim: each agent's resident memory grows in steps
(allocator arenas, transport buffers) at any point of a run, late ones included, and a bound on
the growth over a shorter run would say less about a slow leak.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from .helpers import cli

pytestmark = pytest.mark.slow

_AGENT = re.compile(
    r"agent (\d+): (\d+) steps at ([\d.]+) steps/s \(\S+ µs CPU per step in the main thread, "
    r"\S+ over all threads\), "
    r"RSS ([\d.]+) MB, USS [\d.]+ MB "
    r"\(RSS after warm-up ([\d.]+) MB\); received (\d+), injected drops (\d+), lost (\d+), "
    r"late (\d+), invalid (\d+)"
)


def test_32_agents_5000_steps_lose_nothing_and_memory_stays_flat(tmp_path: Path) -> None:
    out = tmp_path / "load"
    res = cli(
        "run",
        "--steps",
        "5000",
        "--out",
        str(out),
        "--set",
        "graph={kind='ring', agents=32}",
        "--set",
        "reference.initial={kind='uniform', low=0.0, high=10.0, seed=1}",
        "--set",
        "reference.input={kind='zero'}",
        timeout=1200,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    rows = [m.groups() for m in _AGENT.finditer(res.stderr)]
    assert len(rows) == 32, res.stderr[-3000:]
    growth = []
    for agent, steps, _rate, rss, rss_warm, received, _inj, lost, late, invalid in rows:
        assert int(steps) == 5000
        # in lockstep nothing is lost outside the shim: every neighbour message of every step
        assert (int(received), int(lost), int(late), int(invalid)) == (2 * 5000, 0, 0, 0), agent
        growth.append(float(rss) - float(rss_warm))
    # resident memory is flat over the run: well under a megabyte per thousand steps
    assert max(growth) < 5.0, f"RSS growth per agent (MB): {growth}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["network"]["missing_telemetry"] == 0
    print(
        f"RSS growth over 4,900 steps: max {max(growth):.2f} MB, mean "
        f"{sum(growth) / len(growth):.2f} MB per agent"
    )
