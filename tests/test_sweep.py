"""``dat-runtime sweep``: a grid of simulations on Dask, resumable, refusing bad input.

A Dask scheduler and two workers are started as separate processes on loopback (ports chosen by
the OS, read back from the scheduler file) for the module and stopped after it.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dat_runtime import sweeps as sweep
from dat_runtime.errors import ConfigError

from .conftest import paper, stop, wait_for
from .helpers import cli, start

BIN = Path(sys.executable).parent
GRID = ["network.drop_prob=0.0,0.3", "algorithm.tau=0,5"]
SMALL = ["--trials", "6", "--steps", "60", "--seed", "9"]
FIGURES = ["error_of_mean", "error_of_mean_se", "mean_error_norm", "mean_error_norm_se",
           "delta", "max_lemma4_z", "bound", "lemma4_error"]  # fmt: skip


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The address of a scheduler with two single-threaded workers, each its own process."""
    d = tmp_path_factory.mktemp("dask")
    file = d / "scheduler.json"
    procs = [
        subprocess.Popen(
            [
                BIN / "dask",
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(file),
            ],
            stdout=subprocess.DEVNULL,
            stderr=(d / "scheduler.log").open("w"),
        )
    ]
    try:
        wait_for(lambda: _address(file) is not None, 60, "the scheduler file")
        address = _address(file)
        for i in range(2):
            procs.append(
                subprocess.Popen(
                    [
                        BIN / "dask",
                        "worker",
                        address,
                        "--nthreads",
                        "1",
                        "--no-nanny",
                        "--no-dashboard",
                        "--host",
                        "127.0.0.1",
                        "--name",
                        f"w{i}",
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=(d / f"worker{i}.log").open("w"),
                )
            )
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=90)
        yield address
    finally:
        for p in reversed(procs):
            stop(p, grace_s=20)


def _address(file: Path) -> str | None:
    try:
        return json.loads(file.read_text())["address"]
    except (OSError, ValueError, KeyError):  # not written yet, or not whole yet
        return None


def _values(table: pd.DataFrame) -> pd.DataFrame:
    cols = ["network.drop_prob", "algorithm.tau", "point", "status", *FIGURES]
    return table[cols].reset_index(drop=True)


def test_cluster_local_and_separate_simulate_calls_give_the_same_sweep(
    tmp_path: Path, scheduler: str
) -> None:
    # the separate processes, with each point's trials split over three tasks
    res = cli("sweep", *[a for g in GRID for a in ("--grid", g)], *SMALL, "--scheduler",
              scheduler, "--trials-per-task", "2", "--out", str(tmp_path / "remote"))  # fmt: skip
    assert res.returncode == 0, res.stderr
    remote = sweep.read(tmp_path / "remote")
    assert list(remote["status"]) == ["done"] * 4
    assert "4 points (4 run, 0 resumed, 0 refused)" in res.stdout, res.stdout
    # the embedded default, a LocalCluster, one task per point
    local = sweep.run(None, GRID, trials=6, steps=60, seed=9, workers=2,
                      out=tmp_path / "local").table  # fmt: skip
    pd.testing.assert_frame_equal(_values(remote), _values(local), check_exact=True)
    # separate `dat-runtime simulate` calls of each point (the command, in this process)
    from typer.testing import CliRunner

    from dat_runtime.cli import app

    for _, row in local.iterrows():
        out = tmp_path / f"sim-{row['point']}"
        res = CliRunner().invoke(app, ["simulate", *SMALL,
                                       "--set", f"network.drop_prob={row['network.drop_prob']}",
                                       "--set", f"algorithm.tau={row['algorithm.tau']}",
                                       "--out", str(out)])  # fmt: skip
        assert res.exit_code == 0, res.output
        final = json.loads((out / "summary.json").read_text())["final"]
        for name in FIGURES:
            assert row[name] == final[name], name  # value for value
        point = json.loads((tmp_path / "local" / "points" / row["point"] / "summary.json")
                           .read_text())  # fmt: skip
        assert point["final"] == final
        assert point["config"]["algorithm"]["tau"] == row["algorithm.tau"]


def test_trials_split_over_tasks_give_the_same_samples() -> None:
    params = paper("network.latency=1")
    whole = sweep.run_trials(params, 80, 4, "full", "numba", 0, 7)
    parts = [sweep.run_trials(params, 80, 4, "full", "numba", a, n) for a, n in [(0, 3), (3, 4)]]
    assert np.array_equal(np.concatenate([p[0] for p in parts]), whole[0])
    assert np.array_equal(np.concatenate([p[1] for p in parts]), whole[1])
    # and they are the recorded last step of one simulate
    from dat_runtime.sim import simulate

    sim = simulate(params, trials=7, steps=80, seed=4)
    assert np.array_equal(sim.x[-1], whole[0]) and np.array_equal(sim.r[-1], whole[1])


def test_resume_runs_only_what_is_missing_and_refuses_inadmissible_gains(
    tmp_path: Path, scheduler: str
) -> None:
    out = tmp_path / "s"
    grid = {"algorithm.epsilon": [0.125, 0.75], "network.drop_prob": [0.0, 0.5]}
    first = sweep.run(None, grid, trials=4, steps=40, scheduler=scheduler, out=out)
    t = first.table
    assert (first.ran, first.resumed, first.refused) == (2, 0, 2)
    refused = t[t["status"] == "refused"]
    assert list(refused["algorithm.epsilon"]) == [0.75, 0.75]
    assert refused["reason"].str.startswith("algorithm.epsilon = 0.75 is outside").all()
    assert not refused["admissible"].any() and t[t["status"] == "done"]["admissible"].all()
    assert refused["error_of_mean"].isna().all() and refused["bound"].notna().all()
    assert not any((out / "points" / k).exists() for k in refused["point"])
    # nothing left to run: no task at all, the same table
    again = sweep.run(None, grid, trials=4, steps=40, scheduler=scheduler, out=out)
    assert (again.ran, again.resumed) == (0, 2)
    pd.testing.assert_frame_equal(again.table, t, check_exact=True)
    # one point lost: only it runs again, to the same values
    done = t[t["status"] == "done"]["point"].tolist()
    mtime = (out / "points" / done[0] / "summary.json").stat().st_mtime_ns
    import shutil

    shutil.rmtree(out / "points" / done[1])
    third = sweep.run(None, grid, trials=4, steps=40, scheduler=scheduler, out=out)
    assert (third.ran, third.resumed) == (1, 1)
    assert (out / "points" / done[0] / "summary.json").stat().st_mtime_ns == mtime
    pd.testing.assert_frame_equal(third.table, t, check_exact=True)
    # another trial count is another point
    other = sweep.run(None, grid, trials=5, steps=40, scheduler=scheduler, out=out)
    assert other.ran == 2 and set(other.table["point"]).isdisjoint(done)
    # --allow-inadmissible runs them, still marked inadmissible
    forced = sweep.run(None, grid, trials=4, steps=40, scheduler=scheduler, out=out,
                       allow_inadmissible=True).table  # fmt: skip
    assert (forced["status"] == "done").all()
    assert list(forced["admissible"]) == list(t["admissible"])
    # dat-runtime plot SWEEP_DIR: one PNG per swept number
    from typer.testing import CliRunner

    from dat_runtime.cli import app

    res = CliRunner().invoke(app, ["plot", str(out), "--out", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in (tmp_path / "fig").iterdir())
    assert pngs == ["sweep-algorithm_epsilon.png", "sweep-network_drop_prob.png"]
    assert all((tmp_path / "fig" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in pngs)


@pytest.mark.parametrize(
    ("grid", "message"),
    [
        (["network.no_such=1,2"], "--grid network.no_such: no such config key"),
        (["network.drop_prob=0.1,[0.2"], "--grid network.drop_prob: '[0.2' does not parse"),
        (["network.drop_prob=0.1,abc"], "--grid network.drop_prob=abc: network.drop_prob:"),
        (["network.drop_prob=0.1,1.5"], "--grid network.drop_prob=1.5: network.drop_prob:"),
        (["network.drop_prob="], "--grid network.drop_prob: expected comma-separated values"),
        ([], "--grid: the grid is empty"),
    ],
)
def test_bad_grids_are_refused_before_anything_runs(
    tmp_path: Path, grid: list[str], message: str
) -> None:
    with pytest.raises(ConfigError) as err:
        sweep.run(None, grid, out=tmp_path / "s", scheduler="tcp://127.0.0.1:9")
    assert str(err.value).startswith(message), err.value
    assert not (tmp_path / "s").exists()


def test_cli_refuses_with_one_line_and_an_unreachable_scheduler_does_not_hang(
    tmp_path: Path,
) -> None:
    res = cli("sweep", "--grid", "network.nope=1", "--out", str(tmp_path / "a"))
    assert res.returncode == 2
    assert res.stderr == "error: --grid network.nope: no such config key\n"
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    res = cli("sweep", "--grid", "network.drop_prob=0.1", "--scheduler", f"tcp://127.0.0.1:{port}",
              "--out", str(tmp_path / "b"), timeout=180)  # fmt: skip
    took = time.monotonic() - t0
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"error: --scheduler tcp://127.0.0.1:{port}: cannot reach a Dask scheduler within 5 s"
    ), res.stderr
    print(f"unreachable scheduler refused after {took:.1f} s")


def test_ctrl_c_keeps_finished_points_and_the_next_run_resumes(
    tmp_path: Path, scheduler: str
) -> None:
    """Ctrl-C while points are still to do: the sweep exits 130, keeps the points it finished and
    no half-written one, and the same command runs the rest.  Points are left to do when the
    signal comes: it is sent within 5 ms of the first point's directory, and the sweep's 16 tasks
    (10 trials of 10,000 steps each, about 0.3 s on a warm worker) take the two workers over a
    second, where the sweep takes its KeyboardInterrupt within 0.1 s (``as_completed`` waits in
    steps of 0.1 s)."""
    out = tmp_path / "s"
    args = ["sweep", "--grid", "network.drop_prob=0.0,0.1,0.2,0.3,0.4,0.5,0.6,0.7", "--trials",
            "20", "--steps", "10000", "--scheduler", scheduler, "--out", str(out)]  # fmt: skip
    proc = start(*args)
    try:
        points = out / "points"
        wait_for(lambda: points.is_dir() and any(not p.name.startswith(".")
                                                 for p in points.iterdir()),
                 180, "a finished point", every=0.005)  # fmt: skip
        proc.send_signal(signal.SIGINT)
        outp, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
    assert proc.returncode == 130, err
    assert "more points finished and kept in" in outp, outp
    table = sweep.read(out)
    done = table[table["status"] == "done"]
    print(f"\n{len(done)} of 8 points done at Ctrl-C")
    assert 1 <= len(done) < 8 and set(table["status"]) <= {"done", "pending"}
    for key in done["point"]:
        assert (points / key / "summary.json").is_file()
    assert not [p for p in points.iterdir() if p.name.startswith(".")]  # no half-written point
    res = cli(*args)
    assert res.returncode == 0, res.stderr
    assert f"({8 - len(done)} run, {len(done)} resumed, 0 refused)" in res.stdout
    final = sweep.read(out)
    assert (final["status"] == "done").all()
    before = done.set_index("point")[FIGURES]
    pd.testing.assert_frame_equal(final.set_index("point").loc[before.index, FIGURES], before,
                                  check_exact=True)  # fmt: skip
