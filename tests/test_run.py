"""``dat-runtime run``: real agent processes over Zenoh on loopback, against the simulator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dat_runtime.sim import simulate

from .conftest import paper


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dat_runtime", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _no_children_left(out: Path) -> None:
    """No agent or monitor of this run (their command lines name its results dir) is running."""
    found = subprocess.run(
        ["pgrep", "-f", f"dat_runtime (agent|monitor) {out}"], capture_output=True, text=True
    )
    assert found.stdout.strip() == "", f"left running: {found.stdout}"


def _trace(out: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(out / "trace.parquet")
    return {c: t.column(c).to_numpy() for c in t.column_names}


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_lockstep_run_equals_the_simulator(tmp_path: Path, model: str) -> None:
    out = tmp_path / "run"
    res = cli(
        "run",
        "--steps",
        "300",
        "--seed",
        "17",
        "--stages",
        "10",
        "--set",
        f"network.drop_model='{model}'",
        "--out",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    assert "network: injected drops" in res.stdout
    got = _trace(out)
    params = paper(f"network.drop_model='{model}'")
    sim = simulate(params, trials=1, steps=300, seed=17)
    assert len(got["x"]) == 300 * 4
    np.testing.assert_allclose(got["x"].reshape(300, 4), sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r"].reshape(300, 4), sim.r[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got["r_hat"].reshape(300, 4), sim.r_hat[:, 0], atol=1e-9, rtol=0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == "run" and summary["complete"] is True
    net = summary["network"]["per_agent"]
    assert sum(net["lost"]) == 0 and sum(net["invalid"]) == 0
    assert sum(net["injected_drops"]) > 0
    _no_children_left(out)


def test_realtime_run_completes_and_reports_drops(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    res = cli(
        "run", "--steps", "100", "--clock", "realtime", "--period-ms", "20", "--out", str(out)
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["clock"] == "realtime" and summary["complete"] is True
    net = summary["network"]["per_agent"]
    # injected drops follow p = 0.5 (6 directed links × 100 steps); real losses are counted apart
    injected = sum(net["injected_drops"])
    assert abs(injected - 300) < 5 * np.sqrt(600 * 0.25) * 2
    assert all(v >= 0 for v in net["lost"])
    assert "lost" in res.stdout
    _no_children_left(out)
