"""``dat-runtime agent`` validates, then execs into a lean second stage (runtime/agent_exec.py)."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.app.agent import agent_spec
from dat_runtime.runtime import agent_exec
from dat_runtime.runtime.agent_process import AgentPlan
from dat_runtime.runtime.session import Network

from .helpers import cli


def _plan() -> AgentPlan:
    cfg = config.load(
        None,
        ["runtime.burst={p_good_to_bad=0.1, p_bad_to_good=0.5}", "runtime.clock='realtime'"],
    )
    return AgentPlan(
        agent_spec(cfg),
        config.resolve(cfg),
        2,
        Network(mode="client", connect=("tcp/127.0.0.1:7447",)),
        announce=True,
        heartbeat=Path("/tmp/hb"),
        rejoin=True,
    )


def test_the_plan_survives_the_hand_over(monkeypatch: pytest.MonkeyPatch) -> None:
    plan = _plan()
    where = agent_exec.write_plan(plan)
    assert where.startswith("fd:")
    monkeypatch.setenv(agent_exec.PLAN_ENV, where)
    got = agent_exec.read_plan()
    assert agent_exec.PLAN_ENV not in os.environ
    with pytest.raises(OSError):  # read once: the descriptor is closed
        os.fstat(int(where[3:]))
    assert got.spec == plan.spec
    assert got.spec.burst == {
        "p_good_to_bad": 0.1,
        "p_bad_to_good": 0.5,
        "loss_good": 0.0,
        "loss_bad": 1.0,
    }
    assert (got.agent_id, got.net, got.announce, got.rejoin, got.heartbeat) == (
        2,
        plan.net,
        True,
        True,
        Path("/tmp/hb"),
    )
    for name in ("edges", "drop_prob", "x0", "r0", "phi"):
        np.testing.assert_array_equal(getattr(got.params, name), getattr(plan.params, name))
    assert got.params.neighbours(2) == plan.params.neighbours(2)
    assert [s.values(np.arange(50)).tolist() for s in got.params.inputs] == [
        s.values(np.arange(50)).tolist() for s in plan.params.inputs
    ]


def test_a_plan_file_is_read_and_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "x.plan"
    path.write_bytes(pickle.dumps(_plan()))
    monkeypatch.setenv(agent_exec.PLAN_ENV, f"file:{path}")
    assert agent_exec.read_plan().agent_id == 2
    assert not path.exists()


@pytest.mark.parametrize("value", ["", "pipe:3", "fd3", "/tmp/x.plan"])
def test_a_bad_plan_location_is_refused(value: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(agent_exec.PLAN_ENV, value)
    with pytest.raises(SystemExit) as refused:
        agent_exec.read_plan()
    # a message as the code: printed, exit status 1
    assert refused.value.code == f"{agent_exec.PLAN_ENV}={value!r}: expected fd:N or file:PATH"


def test_a_missing_plan_file_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(agent_exec.PLAN_ENV, "file:/nonexistent/x.plan")
    with pytest.raises(FileNotFoundError):
        agent_exec.read_plan()


def test_something_else_than_a_plan_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "x.plan"
    path.write_bytes(pickle.dumps({"agent_id": 2}))
    monkeypatch.setenv(agent_exec.PLAN_ENV, f"file:{path}")
    with pytest.raises(SystemExit) as refused:
        agent_exec.read_plan()
    assert refused.value.code == f"{agent_exec.PLAN_ENV}: not an agent plan but a dict"


def _maps(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


def test_the_agent_runs_lean_in_the_same_process_under_the_same_command_line() -> None:
    """Same PID and command line; once it waits for its neighbours it has Zenoh loaded but neither
    pydantic nor SciPy (the validation stage had pydantic; SciPy comes only with filterpy); and
    SIGTERM still ends it with 143."""
    argv = [
        sys.executable,
        "-m",
        "dat_runtime",
        "agent",
        "--id",
        "0",
        "--set",
        "runtime.ready_timeout_s=60",
        "--set",
        "runtime.run='lean'",
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        lean = False
        while time.monotonic() < end and proc.poll() is None:
            maps = _maps(proc.pid)
            if "zenoh.abi3.so" in maps and "_pydantic_core" not in maps:
                lean = True
                break
            time.sleep(0.05)
        assert lean, proc.stderr.read() if proc.poll() is not None else "no lean stage"
        time.sleep(0.5)  # it goes on waiting for agent 1 (nobody starts it)
        maps = _maps(proc.pid)
        assert "zenoh.abi3.so" in maps and "_pydantic_core" not in maps
        assert "site-packages/scipy/" not in maps
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")[:-1]
        assert [a.decode() for a in cmdline] == argv
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 143
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_a_bad_configuration_is_refused_before_the_hand_over() -> None:
    res = cli("agent", "--id", "7", timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ["error: --id 7: the graph has agents 0..3"]


@pytest.mark.parametrize(
    ("clock", "start_at", "wait_go", "rejoin", "expect"),
    [
        ("realtime", 1000.0, False, False, True),  # started after the common start: a restart
        ("realtime", 1000.0, False, True, True),  # told already
        ("realtime", 1001.0, False, False, False),  # before it: the run's first start
        ("realtime", None, False, False, False),  # the launcher's GO will say when
        ("realtime", 1000.0, True, False, False),  # a launched agent: the GO says, or --rejoin
        ("lockstep", 1000.0, False, False, False),  # no common time to tell a restart by
    ],
)
def test_a_realtime_agent_started_after_the_common_start_joins_the_run_under_way(
    clock: str, start_at: float | None, wait_go: bool, rejoin: bool, expect: bool, capsys
) -> None:
    """What a container engine's restart policy restarts (the same command, the same
    environment) learns from the run's common start time that it is a restart."""
    sets = [f"runtime.clock='{clock}'"]
    if start_at is not None:
        sets.append(f"runtime.start_at={start_at}")
    cfg = config.load(None, sets)
    plan = AgentPlan(
        agent_spec(cfg), config.resolve(cfg), 1, Network(), wait_go=wait_go, rejoin=rejoin
    )
    got = agent_exec.joining_late(plan, now=1000.5)
    assert got.rejoin is expect
    assert (got is plan) is (expect == rejoin)  # nothing else changes
    said = capsys.readouterr().err
    assert ("joining it under way" in said) is (expect and not rejoin)
