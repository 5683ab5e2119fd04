"""Faults injected into real runs: an agent process killed mid-run and restarted by the launcher's
supervisor, a router restarted under a run of client-mode agents (lockstep and realtime).

Every process a test starts is stopped in a ``finally`` (the launcher stops its own children).  No
timing assertions: the timeouts only bound how long a broken build can hang.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.core import theory
from dat_runtime.runtime.agent_journal import Segment, agent_digest, agent_path, read_segments
from dat_runtime.runtime.journal_file import read
from dat_runtime.sim import simulate
from dat_runtime.transport.inprocess import InProcessHub
from dat_runtime.transport.loopback import free_tcp_ports, loopback
from dat_runtime.transport.shim import FaultShim
from dat_runtime.transport.zenoh_transport import make_config

from .conftest import paper, stop
from .helpers import Lines, agent_pid, start, trace


# hold_s: the launcher is stopped (SIGSTOP) that long right after the kill, so the restart comes
# late.  Lockstep rule it checks: agent 3, the leaf beyond agent 2, is then isolated and must wait
# for agent 2 (up to runtime.restart_wait_s), not run alone to the end of the run; otherwise the
# restarted agent finds it finished and agents 0-1-2 track the average of their own three
# references, not of the four.  The wait is runtime.timeout_s under --restart on-failure, and the
# rules bound it by timeout_s in any case: set to 60 s here, because on a loaded machine the
# restart (the 2 s hold, then a fresh interpreter's start) can take longer than the default 10 s,
# and then the leaf gives up, runs alone to the end and never sees the new process's token.
@pytest.mark.parametrize(
    ("clock", "steps", "hold_s"),
    [("lockstep", 5000, 2.0), ("realtime", 2500, 0.0)],
    ids=["lockstep", "realtime"],
)
def test_killed_agent_is_restarted_rejoins_and_converges(
    tmp_path: Path, clock: str, steps: int, hold_s: float
) -> None:
    """SIGKILL agent 2 of the paper example (path 0-1-2-3) once the run is under way: its
    neighbours take it for gone and go on (lockstep: the isolated leaf, agent 3, waits for it up
    to ``runtime.restart_wait_s``), the supervisor restarts it, it rejoins at the current step
    (lockstep: its neighbours' earliest newest step; realtime: the common clock's) with fresh
    state and its error comes back under the bound of theor:conv."""
    victim = 2
    out = tmp_path / "crash"
    run = start(
        "run",
        "--clock",
        clock,
        "--period-ms",
        "10",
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
        "--set",
        "runtime.timeout_s=60",
        "--out",
        str(out),
    )
    try:
        err = Lines(run.stderr)
        # the monitor prints a progress line at every tenth of the run
        assert err.wait_for(lambda x: x.startswith("step "), 180), err.text()
        pid = agent_pid(run.pid, victim)
        assert pid is not None
        killed = _kill_mid_batch(pid, out, victim)
        if hold_s:
            os.kill(run.pid, signal.SIGSTOP)
            try:
                time.sleep(hold_s)
            finally:
                os.kill(run.pid, signal.SIGCONT)
        out_lines = Lines(run.stdout)
        run.wait(timeout=400)
        stdout = out_lines.until_closed(30)
        err.until_closed(30)
    finally:
        stop(run)
    assert run.returncode == 0, err.text()
    summary = json.loads((out / "summary.json").read_text())
    faults = summary["faults"]
    a = faults["per_agent"][victim]
    print("faults", json.dumps(a))
    assert (a["failures"], a["exit_statuses"], a["restarts"], a["finished"]) == (1, [-9], 1, True)
    assert faults["agent_failures"] == faults["agent_failures_survived"] == 1
    # both neighbours (1 and 3) saw it go and come back (realtime: at least one; agent 3, a leaf
    # with no other neighbour, may have run on alone to the end of the run before the restart)
    assert a["neighbours_saw_gone"] >= 2
    assert a["neighbours_saw_back"] >= (2 if clock == "lockstep" else 1)
    if clock == "lockstep":  # they held for it: none of its messages was given up on
        assert a["neighbours_saw_lost"] == 0
    assert "survived" in stdout and "rejoined" in stdout
    # the monitor's ack covered the restarted agent's own steps (after its predecessor's gap): it
    # did not wait out runtime.monitor_outage_s for a receipt from step 0 on
    assert "(runtime.monitor_outage_s); exiting" not in err.text()
    rejoin = a["rejoined_at"]
    params = paper()
    assert 0 < rejoin < steps - 300, rejoin  # it really rejoined mid-run, with room to converge

    assert summary["steps_recorded"] == steps
    t = trace(out, steps)
    x, r = t["x"], t["r"]
    for i in (0, 1, 3):  # the agents that stayed up miss no step
        assert np.isfinite(x[:, i]).all(), i
    # every step each neighbour's message was received or lost: the counters of both of agent 2's
    # processes add up (the restarted one's start at zero)
    net, recorded = summary["network"]["per_agent"], np.isfinite(x).sum(axis=0)
    for i, degree in enumerate((1, 2, 2, 1)):
        assert net["received"][i] + net["lost"][i] == degree * recorded[i], (i, net)
    # the restarted agent reports every step from the one it rejoined at; its missing steps are
    # those between its first process's last telemetry and the rejoin (lockstep: often none, the
    # run held at the failure)
    assert np.isfinite(x[rejoin:, victim]).all()
    gap = np.flatnonzero(np.isnan(x[:, victim]))
    assert gap.size == 0 or gap[-1] < rejoin
    if clock == "realtime":  # the clock went on while it restarted
        assert gap.size > 0
    # nothing lost on SIGKILL: every step the first process completed (its journal: mid-batch, so
    # some never went out as telemetry) is in the trace, its own record below the rejoin
    first, second = _segments(out, victim)
    assert (first.first, first.end, second.first) == (0, killed, rejoin)
    assert set(first.steps) == set(range(killed))
    assert np.isfinite(x[:killed, victim]).all()
    mine = np.array([first.steps[m][params.stages - 1] for m in range(min(killed, rejoin))])
    np.testing.assert_array_equal(x[: len(mine), victim], mine)
    assert "agent 2: handed over" in err.text()
    print(f"first process completed {killed} steps, the second rejoined at {rejoin}")
    if clock == "lockstep":  # deterministic up to the kill: the simulator's trial 0
        sim = simulate(paper("init.x=20.0"), trials=1, steps=killed, seed=3).x[:, 0]
        np.testing.assert_allclose(mine, sim[: len(mine), victim], atol=1e-9, rtol=0)
        # the steps both processes did (killed − rejoin of them) count once, those neither did
        # (rejoin − killed: killed mid-step, its neighbours already past it) not at all: on each
        # link into the victim, the shim's drops are θ's zeros over the steps counted, a pure
        # function of the seed
        counted = np.zeros(steps, dtype=bool)
        counted[: min(killed, rejoin)] = counted[rejoin:] = True
        with FaultShim(
            InProcessHub({victim: [1, 3], 1: [victim], 3: [victim]}).transport(victim),
            seed=3,
            drop_prob=dict(params.neighbours(victim)),
            model=params.drop_model,
        ) as shim:
            theta = np.array([shim.theta(m) for m in range(steps)])
        for row in summary["network"]["per_link"]:
            if row["receiver"] == victim:
                k = [j for j, _ in params.neighbours(victim)].index(row["sender"])
                assert row["injected_drops"] == int((~theta[counted, k]).sum()), row
    # fresh state (x = 20) is far from the average; by robustness to initialisation its error
    # comes back under the bound of theor:conv
    bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
    r_bar = r[:, [0, 1, 3]].mean(axis=1)  # the true references: agent 2's is NaN in its gap
    r_bar[rejoin:] = r[rejoin:].mean(axis=1)
    error = np.abs(x[:, victim] - r_bar)
    print(
        f"rejoined at {rejoin}: error then {error[rejoin]:.3f}, last 200 mean "
        f"{error[-200:].mean():.3f}, bound {bound:.3f}"
    )
    # (the first process's telemetry may overlap the rejoin step by one: that record is kept)
    assert error[rejoin : rejoin + 5].max() > 5 * bound
    assert error[-200:].mean() < bound


def _segments(out: Path, agent: int) -> list[Segment]:
    """What each process of ``agent`` journaled in the run writing ``out`` (read only)."""
    cfg = config.from_dict(json.loads((out / "config.json").read_text()))
    stages = cfg.algorithm.stages
    digest = agent_digest(cfg.runtime.run, agent, cfg.run.steps, cfg.run.seed, stages)
    return read_segments(iter(read(agent_path(out, agent), digest)), agent)


def _kill_mid_batch(pid: int, out: Path, agent: int) -> int:
    """SIGKILL agent ``agent`` (process ``pid``) of the run writing ``out`` while its telemetry
    batch holds steps it has not sent: it is stopped (SIGSTOP) and its journal read, and let go
    for a moment again while the steps it completed fill whole batches.  Returns how many steps
    it had completed."""
    cfg = config.from_dict(json.loads((out / "config.json").read_text()))
    every = config.telemetry_batch(cfg)
    for _ in range(500):
        os.kill(pid, signal.SIGSTOP)
        while Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "T":
            time.sleep(0.001)
        (seg,) = _segments(out, agent)
        if seg.end % every:
            os.kill(pid, signal.SIGKILL)
            return seg.end
        os.kill(pid, signal.SIGCONT)
        time.sleep(0.002)
    raise AssertionError(f"agent {agent} was never caught mid-batch")


def _step_of(line: str) -> int:
    """The step of a monitor progress line ``step K/T ...`` (−1 for another line)."""
    head = line.split("/", 1)[0]
    return int(head[5:]) if head.startswith("step ") and head[5:].isdigit() else -1


def _router_run(tmp_path: Path, name: str, sets: list[str], outage_at: int, realtime: bool = False):
    """A Python router, the monitor and the paper example's 4 agents in client mode on loopback;
    the router is SIGKILLed once the monitor's progress shows step ``outage_at``, and started again
    on the same port.  Returns (summary, trace x, agents' RESULT reports, router outage), the
    outage as (seconds from the SIGKILL until the new router's port accepts TCP connections,
    seconds until it has said READY)."""
    (port,) = free_tcp_ports(1)
    ep = loopback(port)
    common = ["--zenoh-mode", "client", "--connect", ep, "--set", f"runtime.run='{name}'"]
    for s in sets:
        common += ["--set", s]
    out = tmp_path / name
    procs: list[subprocess.Popen] = []
    try:
        router = start("router", "--listen", ep, "--announce")
        procs.append(router)
        assert router.stdout.readline().strip() == "READY"
        monitor = start("monitor", *common, "--out", str(out), "--announce")
        procs.append(monitor)
        assert monitor.stdout.readline().strip() == "READY"
        progress = Lines(monitor.stderr)
        go = ["--wait-go"] if realtime else []
        agents = [
            start(
                "agent",
                "--id",
                str(i),
                *common,
                "--expect-monitor",
                "--announce",
                *go,
                stdin=subprocess.PIPE,
            )
            for i in range(4)
        ]
        procs.extend(agents)
        for a in agents:  # every agent is ready; realtime: then the common start, as run does it
            assert a.stdout.readline().strip() == "READY", a.stderr.read()
        if realtime:
            epoch = time.time() + 0.5
            for a in agents:
                a.stdin.write(f"GO {epoch!r}\n")
                a.stdin.flush()
        assert progress.wait_for(lambda x: _step_of(x) >= outage_at, 240), progress.text()
        router.kill()
        router.wait()
        t_down = time.monotonic()
        router = start("router", "--listen", ep, "--announce")
        procs.append(router)
        listening_s = _until_listening(port, t_down)
        assert router.stdout.readline().strip() == "READY"
        restart_s = (listening_s, time.monotonic() - t_down)
        reports = []
        for a in agents:
            stdout, stderr = a.communicate(timeout=300)
            assert a.returncode == 0, stderr
            reports.append(json.loads(stdout.strip().splitlines()[-1].removeprefix("RESULT ")))
        assert monitor.wait(timeout=120) == 0, progress.text()
    finally:
        stop(*procs)
    summary = json.loads((out / "summary.json").read_text())
    x = trace(out, summary["steps_recorded"])["x"]
    return summary, x, reports, restart_s


def _until_listening(port: int, since: float, timeout: float = 60.0) -> float:
    """Seconds from ``since`` until a TCP connection to the loopback ``port`` is accepted (polled
    every 5 ms: the clients cannot have reconnected earlier)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return time.monotonic() - since
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing listens on port {port} after {timeout} s") from None
            time.sleep(0.005)


def test_router_restart_lockstep_run_resumes(tmp_path: Path) -> None:
    """Every agent reaches the others through one router; it is killed and restarted mid-run.
    The agents, cut off, hold; the clients reconnect; the run resumes where it stopped, the
    messages put during the outage are recovered from the neighbours, and so wherever telemetry
    reached the monitor the trace is still the simulator's."""

    steps = 3000
    summary, x, reports, restart_s = _router_run(
        tmp_path, "rrlock", ["run.steps=3000", "run.seed=4"], 300
    )
    print("router down", round(restart_s[0], 2), "s; agents", reports)
    assert summary["steps_recorded"] == steps
    for rep in reports:
        assert rep["steps"] == steps and rep["gone"] >= 1 and rep["back"] >= 1, rep
        assert rep["lost"] == 0, rep  # nothing given up on: the run paused and resumed
    sim = simulate(paper(), trials=1, steps=steps, seed=4).x[:, 0]
    have = np.isfinite(x)
    print("telemetry records missing (put during the outage):", int((~have).sum()))
    assert have[-1].all() and have.mean() > 0.9
    np.testing.assert_allclose(x[have], sim[have], atol=1e-9, rtol=0)


def test_router_restart_realtime_run_counts_the_outage_as_lost(tmp_path: Path) -> None:
    """The same outage under the realtime clock: steps go on by the wall clock, so the messages of
    the outage are lost, counted, and the exchange resumes after the clients reconnect.

    How many: a link j → i carries nothing from the router's SIGKILL until both clients are
    connected to the new router again.  That is no sooner than the new router's port accepts TCP
    connections (``listening_s`` after the kill, measured by connecting to it), and no later than
    the longest back-off a client retries its router with (``retry_period_ms``'s maximum,
    make_config: 1 s) after the router is up (``ready_s``: its READY line read).  Every step
    whose exchange falls in that outage is lost: per link, lost is at least listening_s /
    period, and at most (ready_s + the longest retry period) / period, give or take the steps in
    flight at either end (3), once the messages that did come but after their step's deadline
    (``late``, a loaded machine's, not the outage's) are taken off."""
    period_ms, steps = 20, 1000
    summary, x, reports, (listening_s, ready_s) = _router_run(
        tmp_path,
        "rrreal",
        [f"run.steps={steps}", "runtime.clock='realtime'", f"runtime.period_ms={period_ms}"],
        150,
        realtime=True,
    )
    retry_max_s = inspect.signature(make_config).parameters["retry_period_ms"].default[1] / 1000
    period = period_ms / 1000
    low = math.floor(listening_s / period) - 3
    high = math.ceil((ready_s + retry_max_s) / period) + 3
    print(
        f"router listening after {listening_s:.2f} s, ready after {ready_s:.2f} s: each link must "
        f"lose {low}..{high}; agents",
        reports,
    )
    assert summary["steps_recorded"] == steps
    for rep in reports:
        assert rep["steps"] == steps and rep["gone"] >= 1 and rep["back"] >= 1, rep
        for link in rep["links"].values():
            assert low <= link["lost"] and link["lost"] - link["late"] <= high, (low, high, rep)
            assert link["received"] + link["lost"] == steps, rep  # every step, once
    assert np.isfinite(x[-1]).all()


def test_without_restarts_a_killed_agent_stays_down_and_the_run_goes_on(tmp_path: Path) -> None:
    """``--restart never``: agent 2 is SIGKILLed and stays down; its neighbours take it for gone
    and finish the run, the results hold every step of the others, and ``run`` fails at the end
    saying which agent died."""
    steps, victim = 3000, 2
    out = tmp_path / "down"
    run = start("run", "--steps", str(steps), "--seed", "3", "--out", str(out))
    try:
        err = Lines(run.stderr)
        assert err.wait_for(lambda x: x.startswith("step "), 180), err.text()
        pid = agent_pid(run.pid, victim)
        assert pid is not None
        killed = _kill_mid_batch(pid, out, victim)
        Lines(run.stdout)  # drained, not needed
        run.wait(timeout=400)
        err.until_closed(30)
    finally:
        stop(run)
    assert run.returncode == 2 and "agent 2 failed (exit status -9)" in err.text(), err.text()
    summary = json.loads((out / "summary.json").read_text())
    a = summary["faults"]["per_agent"][victim]
    assert (a["failures"], a["restarts"], a["finished"]) == (1, 0, False)
    assert summary["faults"]["agent_failures_survived"] == 0
    assert a["neighbours_saw_gone"] == 2 and a["neighbours_saw_back"] == 0
    assert summary["steps_recorded"] == steps
    x = trace(out, steps)["x"]
    for i in (0, 1, 3):
        assert np.isfinite(x[:, i]).all(), i
    # every step it completed is in the trace, the ones it never sent taken from its journal by
    # the monitor after the run: the simulator's, as nothing else differed up to the kill
    assert np.isfinite(x[:killed, victim]).all() and np.isnan(x[killed:, victim]).all()
    assert summary["recovery"]["records_from_agent_journals"] > 0
    sim = simulate(paper(), trials=1, steps=killed, seed=3).x[:, 0]
    np.testing.assert_allclose(x[:killed, victim], sim[:, victim], atol=1e-9, rtol=0)
