"""The Rerun dashboard, checked by reading back what Rerun recorded."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dat_runtime.dashboard.sink import parse_target, read_scalars
from dat_runtime.errors import ConfigError

from .test_run import cli, start

RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _trace(out: Path, trial: int = 0) -> dict[str, np.ndarray]:
    t = pq.read_table(out / "trace.parquet")
    cols = {c: t.column(c).to_numpy() for c in t.column_names}
    keep = cols["trial"] == trial
    return {c: v[keep] for c, v in cols.items()}


def _check_recording(rrd: Path, out: Path, steps: int, n_agents: int = 4) -> None:
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    series = read_scalars(rrd)
    t = _trace(out)
    x = t["x"].reshape(steps, n_agents)
    r = t["r"].reshape(steps, n_agents)
    r_hat = t["r_hat"].reshape(steps, n_agents)
    err = x - r.mean(axis=1, keepdims=True)
    for i in range(n_agents):
        got_steps, got = series[f"/error/agent_{i}"]
        np.testing.assert_array_equal(got_steps, np.arange(steps))  # every step is there
        np.testing.assert_allclose(got, err[:, i], atol=1e-12, rtol=0)
        np.testing.assert_allclose(series[f"/agents/{i}/x"][1], x[:, i], atol=1e-12, rtol=0)
        np.testing.assert_allclose(series[f"/agents/{i}/r_hat"][1], r_hat[:, i], atol=1e-12, rtol=0)
    np.testing.assert_allclose(
        series["/tracking/error_norm"][1], np.linalg.norm(err, axis=1), atol=1e-12, rtol=0
    )
    assert np.all(np.isfinite(series["/tracking/delta"][1]))


def test_simulate_saves_a_recording_equal_to_the_results(tmp_path: Path) -> None:
    rrd, out = tmp_path / "sim.rrd", tmp_path / "sim"
    res = cli(
        "simulate",
        "--trials",
        "3",
        "--steps",
        "150",
        "--all-stages",
        "--out",
        str(out),
        "--rerun",
        f"save {rrd}",
    )
    assert res.returncode == 0, res.stderr
    _check_recording(rrd, out, 150)


def test_run_saves_a_recording_equal_to_the_results(tmp_path: Path) -> None:
    rrd, out = tmp_path / "run.rrd", tmp_path / "run"
    res = cli("run", "--steps", "200", "--out", str(out), "--rerun", f"save {rrd}")
    assert res.returncode == 0, res.stderr
    _check_recording(rrd, out, 200)
    # per link: drops injected by the shim, lost by the network, observed delivery rate
    import json

    per_link = json.loads((out / "summary.json").read_text())["network"]["per_link"]
    assert len(per_link) == 6  # 3 links, both directions
    for link in per_link:
        assert link["delivered"] + link["injected_drops"] == 200 and link["lost"] == 0
    series = read_scalars(rrd)
    for i, j in ((0, 1), (1, 2), (2, 3)):
        steps, rate = series[f"/network/links/{i}-{j}/delivery_rate"]
        assert steps[-1] == 199 and 0.3 < rate[-1] < 0.7  # p = 0.5


@pytest.mark.parametrize("text", ["save out.txt", "connect", "spawn now", "loud"])
def test_bad_rerun_targets_are_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="--rerun"):
        parse_target(text)
    res = cli("simulate", "--steps", "5", "--trials", "1", "--rerun", text)
    assert res.returncode == 2 and res.stderr.startswith("error: --rerun")


def test_spawn_without_a_display_says_so(tmp_path: Path) -> None:
    import os

    env_display = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "dat_runtime",
            "simulate",
            "--steps",
            "5",
            "--trials",
            "1",
            "--out",
            str(tmp_path / "s"),
            "--rerun",
            "spawn",
        ],
        capture_output=True,
        text=True,
        env=env_display,
        timeout=120,
    )
    assert res.returncode == 2 and "no display here" in res.stderr


def test_serve_binds_loopback_prints_the_url_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    proc = start(
        "simulate",
        "--steps",
        "50",
        "--trials",
        "1",
        "--out",
        str(tmp_path / "s"),
        "--rerun",
        "serve 127.0.0.1",
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            m = re.search(r"serving (http://127\.0\.0\.1:\d+/\S*)", line)
            url = m.group(1) if m else None
        assert url, "no URL printed"
        with urllib.request.urlopen(url.split("?")[0], timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    found = subprocess.run(["pgrep", "-f", "rerun --serve-web"], capture_output=True, text=True)
    assert found.stdout.strip() == ""


def test_plot_writes_the_paper_figures(tmp_path: Path) -> None:
    import matplotlib.image

    naive, full = tmp_path / "naive", tmp_path / "full"
    assert (
        cli(
            "simulate", "--trials", "4", "--steps", "200", "--mode", "naive", "--out", str(naive)
        ).returncode
        == 0
    )
    assert cli("simulate", "--trials", "4", "--steps", "200", "--out", str(full)).returncode == 0
    figs = tmp_path / "figs"
    res = cli("plot", str(naive), str(full), "--out", str(figs))
    assert res.returncode == 0, res.stderr
    for name in ("fig6-4.png", "fig6-5.png", "fig6-6.png"):
        path = figs / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
        img = matplotlib.image.imread(path)
        assert img.shape[0] > 200 and img.shape[1] > 400 and img.std() > 0.05  # not blank
    res = cli("plot", str(tmp_path / "nothing"), "--out", str(figs))
    assert res.returncode == 2 and "not a results directory" in res.stderr
