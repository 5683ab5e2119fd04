"""Faults injected into real runs: an agent process killed mid-run and restarted by the launcher's
supervisor, a router restarted under a run of client-mode agents (lockstep and realtime).

Every process a test starts is stopped in a ``finally`` (the launcher stops its own children).  No
timing assertions: the timeouts only bound how long a broken build can hang.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from dat_runtime.core import theory

from .conftest import paper


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _agent_pid(launcher: int, agent: int) -> int | None:
    for pid in _children(launcher):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in argv and b"--id" in argv and argv[argv.index(b"--id") + 1] == b"%d" % agent:
            return pid
    return None


class _Lines:
    """Reads a stream on a thread; ``wait_for(prefix)`` blocks until such a line was seen."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, test, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(test(x) for x in self.lines), timeout)

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "dat_runtime", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_killed_agent_is_restarted_rejoins_and_converges(tmp_path: Path) -> None:
    """SIGKILL agent 2 of the paper example (path 0-1-2-3) once the run is under way: its
    neighbours take it for gone and go on, the supervisor restarts it, it rejoins at the current
    step with fresh state and its error comes back under the bound of theor:conv."""
    steps, victim = 5000, 2
    out = tmp_path / "crash"
    run = _cli(
        "run",
        "--steps",
        str(steps),
        "--seed",
        "3",
        "--restart",
        "on-failure",
        "--max-restarts",
        "2",
        "--set",
        "init.x=20.0",  # every agent starts far from the average, the restarted one too
        "--out",
        str(out),
    )
    try:
        err = _Lines(run.stderr)
        # the monitor prints a progress line at every tenth of the run
        assert err.wait_for(lambda x: x.startswith("step "), 180), err.text()
        pid = _agent_pid(run.pid, victim)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        stdout, _ = run.communicate(timeout=400)
    finally:
        _stop(run)
    assert run.returncode == 0, err.text()
    summary = json.loads((out / "summary.json").read_text())
    faults = summary["faults"]
    a = faults["per_agent"][victim]
    print("faults", json.dumps(a))
    assert (a["failures"], a["exit_statuses"], a["restarts"], a["finished"]) == (1, [-9], 1, True)
    assert faults["agent_failures"] == faults["agent_failures_survived"] == 1
    # both neighbours (1 and 3) saw it go and come back
    assert a["neighbours_saw_gone"] >= 2 and a["neighbours_saw_back"] >= 2
    assert "survived" in stdout and "rejoined" in stdout
    start = a["rejoined_at"]
    assert 0 < start < steps - 300, start  # it really rejoined mid-run, with room to converge

    t = pq.read_table(out / "trace.parquet")
    assert summary["steps_recorded"] == steps
    x = t.column("x").to_numpy().reshape(steps, 4)
    r = t.column("r").to_numpy().reshape(steps, 4)
    for i in (0, 1, 3):  # the agents that stayed up miss no step
        assert np.isfinite(x[:, i]).all(), i
    # the restarted agent reports every step from the one it rejoined at
    assert np.isfinite(x[start:, victim]).all() and np.isnan(x[start - 1, victim])
    # fresh state (x = 20) is far from the average; by robustness to initialisation its error
    # comes back under the bound of theor:conv
    params = paper()
    bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
    r_bar = r[:, [0, 1, 3]].mean(axis=1)  # the true references: agent 2's is NaN in its gap
    r_bar[start:] = r[start:].mean(axis=1)
    error = np.abs(x[:, victim] - r_bar)
    print(
        f"rejoined at {start}: error then {error[start]:.3f}, last 200 mean "
        f"{error[-200:].mean():.3f}, bound {bound:.3f}"
    )
    assert error[start] > 5 * bound
    assert error[-200:].mean() < bound
