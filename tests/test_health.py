"""Heartbeat files and ``dat-runtime health``; SIGTERM for a process that is PID 1 (containers)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from dat_runtime.errors import ConfigError
from dat_runtime.runtime.health import GRACE_S, Heartbeat, check
from dat_runtime.transport.loopback import free_tcp_ports, loopback

from .conftest import stop, wait_for
from .helpers import Lines, cli, environment, require, start

# -- the file and the check -----------------------------------------------------------------------


def test_a_running_heartbeat_is_fresh_until_its_promise(tmp_path: Path) -> None:
    f = tmp_path / "hb.json"
    hb = Heartbeat(f, role="agent", ident=2, steps=100, interval_s=1.0, step_bound_s=3.0)
    hb.step(1)
    data = json.loads(f.read_text())
    assert data["phase"] == "running" and data["step"] == 1 and data["id"] == 2
    assert data["fresh_until"] - data["time"] == pytest.approx(1.0 + 3.0 + GRACE_S)
    now = data["time"]
    assert check(f, now + 1).healthy
    assert "agent 2 running at step 1/100" in check(f, now + 1).message
    stale = check(f, data["fresh_until"] + 0.1)
    assert not stale.healthy and "agent 2 is stuck: running at step 1/100" in stale.message


def test_writes_are_throttled_to_the_interval(tmp_path: Path) -> None:
    f = tmp_path / "hb.json"
    hb = Heartbeat(f, role="agent", ident=0, interval_s=60.0)
    hb.step(1)
    for m in range(2, 1000):
        hb.step(m)
    assert json.loads(f.read_text())["step"] == 1  # the next write is due in a minute
    hb.waiting(5.0, "the neighbours")  # a phase change is written at once, and so is the next step
    assert json.loads(f.read_text())["phase"] == "waiting"
    hb.step(1000)
    assert json.loads(f.read_text())["step"] == 1000


def test_waiting_and_done(tmp_path: Path) -> None:
    f = tmp_path / "hb.json"
    hb = Heartbeat(f, role="monitor")
    hb.waiting(30.0, "the Zenoh session")
    data = json.loads(f.read_text())
    assert data["fresh_until"] - data["time"] == pytest.approx(30.0 + GRACE_S)
    h = check(f, data["time"] + 20)
    assert h.healthy and "monitor waiting for the Zenoh session" in h.message
    assert not check(f, data["time"] + 30 + GRACE_S + 1).healthy
    hb.done(7)
    assert json.loads(f.read_text())["phase"] == "done"


def test_missing_or_garbled_files_are_unhealthy(tmp_path: Path) -> None:
    h = check(tmp_path / "none.json")
    assert not h.healthy and "no heartbeat yet" in h.message
    bad = tmp_path / "bad.json"
    for text in ("", "{", '{"phase": "running"}', "[1, 2]", '{"phase": 1, "time": "x"}'):
        bad.write_text(text)
        h = check(bad)
        assert not h.healthy and "unreadable heartbeat" in h.message


def test_an_unwritable_path_is_refused_up_front(tmp_path: Path) -> None:
    hb = Heartbeat(tmp_path / "no" / "such" / "dir" / "hb.json", role="agent")
    with pytest.raises(ConfigError, match=r"^heartbeat .*: cannot write"):
        hb.waiting(1.0)


def test_health_command_exit_codes(tmp_path: Path) -> None:
    f = tmp_path / "hb.json"
    res = cli("health", str(f), env={})
    assert res.returncode == 1 and res.stderr.startswith("unhealthy: ")
    # a promise far beyond the time the check's process may take to start on a busy machine
    Heartbeat(f, role="router", interval_s=600.0).step()
    res = cli("health", env={"DAT_HEARTBEAT": str(f)})
    assert res.returncode == 0 and res.stdout.startswith("healthy: router running")
    data = json.loads(f.read_text())
    f.write_text(json.dumps(data | {"fresh_until": time.time() - 1}))
    res = cli("health", str(f), env={})
    assert res.returncode == 1 and "router is stuck" in res.stderr
    res = cli("health", env={})
    assert res.returncode == 2 and res.stderr == (
        "error: health: no heartbeat file: give PATH or set DAT_HEARTBEAT\n"
    )


# -- real processes: the loop advances, a stopped one is caught, PID 1 stops on SIGTERM ----------


@pytest.fixture
def pid_namespace() -> None:
    """The test runs a process as PID 1 of a new PID namespace: it needs root and unshare(1)."""
    require(
        os.geteuid() == 0 and shutil.which("unshare") is not None,
        "root and unshare(1), to run a process as PID 1 of a new PID namespace",
    )


def _as_pid1(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    """``python -m dat_runtime ARGS`` as PID 1 of a new PID namespace (as in a container)."""
    return start(
        *args, env=env, under=("unshare", "--pid", "--fork", "--kill-child", "--mount-proc")
    )


def _pid1_of(unshare: subprocess.Popen[str], timeout: float = 10) -> int:
    """The host PID of the namespace's PID 1: the child of the unshare process."""
    end = time.monotonic() + timeout
    path = Path(f"/proc/{unshare.pid}/task/{unshare.pid}/children")
    while time.monotonic() < end:
        children = path.read_text().split() if path.exists() else []
        if children:
            return int(children[0])
        time.sleep(0.05)
    raise AssertionError("unshare started no child")


@pytest.mark.usefixtures("pid_namespace")
def test_pid1_waiting_for_a_missing_router_stops_on_sigterm(tmp_path: Path) -> None:
    """A client agent started before its router waits for it (start order does not matter), is
    healthy while it waits, and as PID 1 still ends at once on SIGTERM."""
    (port,) = free_tcp_ports(1)
    hb = tmp_path / "hb.json"
    env = environment(
        {
            "DAT_ID": "1",
            "DAT_ZENOH_MODE": "client",
            "DAT_CONNECT": loopback(port),  # nothing listens there
            "DAT_HEARTBEAT": str(hb),
        }
    )
    agent = _as_pid1(["agent"], env)
    err = Lines(agent.stderr)
    waiting = "waiting for a Zenoh router at " + loopback(port)
    try:
        wait_for(hb.exists, 30, "the heartbeat file")
        data = json.loads(hb.read_text())
        assert data["pid"] == 1 and data["phase"] == "waiting"
        assert cli("health", str(hb), env={}).returncode == 0
        assert err.wait_for(lambda line: waiting in line, 30), err.text()  # between attempts
        os.kill(_pid1_of(agent), signal.SIGTERM)
        # 143: ended by SIGTERM (a PID 1 without a handler ignores it and would go on waiting
        # for the router, then fail with its own status); the timeout only bounds a hang
        code = agent.wait(timeout=30)
    finally:
        stop(agent)
    err = err.until_closed(10)
    assert code == 143, err
    assert "Traceback" not in err


@pytest.mark.usefixtures("pid_namespace")
def test_health_follows_the_agent_loop_and_pid1_stops_on_sigterm(tmp_path: Path) -> None:
    """Router and four client agents configured from the environment, agents started first.
    Agent 0 runs as PID 1: healthy while its loop advances, unhealthy once it is frozen
    (SIGSTOP) past its promise, healthy again when it resumes, and it ends on SIGTERM."""
    (port,) = free_tcp_ports(1)
    common = environment(
        {
            "DAT_ZENOH_MODE": "client",
            "DAT_CONNECT": loopback(port),
            "DAT_HEARTBEAT_S": "0.2",
            "DAT_SET": "run.steps=1000000\nruntime.timeout_s=1.0\nruntime.lease_ms=1000",
        }
    )
    hbs = [tmp_path / f"agent{i}.json" for i in range(4)]
    procs: list[subprocess.Popen[str]] = []
    try:
        agent0 = _as_pid1(["agent"], common | {"DAT_ID": "0", "DAT_HEARTBEAT": str(hbs[0])})
        procs.append(agent0)
        for i in (1, 2, 3):
            env = common | {"DAT_ID": str(i), "DAT_HEARTBEAT": str(hbs[i])}
            procs.append(start("agent", stdout=subprocess.DEVNULL, env=env))
        time.sleep(2.0)  # the agents are up before the router
        procs.append(start("router", stdout=subprocess.DEVNULL, env={"DAT_LISTEN": loopback(port)}))

        def step_of(f: Path) -> int:
            try:
                data = json.loads(f.read_text())
            except (OSError, ValueError):
                return -1
            return data["step"] if data["phase"] == "running" else -1

        wait_for(lambda: all(step_of(f) > 50 for f in hbs), 90, "every agent's loop running")
        assert json.loads(hbs[0].read_text())["pid"] == 1
        first = step_of(hbs[0])
        wait_for(lambda: step_of(hbs[0]) > first, 10, "agent 0's heartbeat to advance")
        res = cli("health", str(hbs[0]))
        assert res.returncode == 0 and res.stdout.startswith("healthy: agent 0 running at step")

        pid1 = _pid1_of(agent0)
        os.kill(pid1, signal.SIGSTOP)  # the process exists, its loop does not advance
        try:
            promised = json.loads(hbs[0].read_text())["fresh_until"]
            assert cli("health", str(hbs[0])).returncode == 0  # within its promise
            time.sleep(max(0.0, promised - time.time()) + 0.5)
            res = cli("health", str(hbs[0]))
            assert res.returncode == 1 and "agent 0 is stuck: running at step" in res.stderr
            assert cli("health", str(hbs[1])).returncode == 0  # its neighbour goes on
        finally:
            os.kill(pid1, signal.SIGCONT)
        stuck_at = step_of(hbs[0])
        wait_for(lambda: step_of(hbs[0]) > stuck_at, 30, "agent 0 to advance again")
        assert cli("health", str(hbs[0])).returncode == 0

        os.kill(pid1, signal.SIGTERM)
        # 143: ended by SIGTERM, which a PID 1 without a handler ignores (it would run on to its
        # millionth step); the timeout only bounds a hang
        code = agent0.wait(timeout=30)
        assert code == 143, agent0.stderr.read()
    finally:
        stop(*procs)
    assert "Traceback" not in agent0.stderr.read()


def test_the_monitor_waits_for_its_router_and_writes_its_heartbeat(tmp_path: Path) -> None:
    """A client monitor started before its router waits for it, then (no agents come) its loop
    runs (heartbeat ``running``), gives up after the idle timeout, writes its results and says
    ``done``."""
    hb = tmp_path / "monitor.json"
    (port,) = free_tcp_ports(1)
    env = environment(
        {
            "DAT_ZENOH_MODE": "client",
            "DAT_CONNECT": loopback(port),
            "DAT_HEARTBEAT": str(hb),
            "DAT_HEARTBEAT_S": "0.1",
            "DAT_IDLE_TIMEOUT": "3",
            "DAT_SET": "runtime.ready_timeout_s=20.0",
            "DAT_OUT": str(tmp_path / "out"),
        }
    )
    mon = start("monitor", stdout=subprocess.DEVNULL, env=env)
    router = None
    phases: set[str] = set()
    try:
        wait_for(hb.exists, 30, "the monitor's heartbeat")
        time.sleep(2.0)  # the monitor is trying to reach a router that is not there yet
        assert json.loads(hb.read_text())["phase"] == "waiting"
        router = start("router", stdout=subprocess.DEVNULL, env={"DAT_LISTEN": loopback(port)})
        end = time.monotonic() + 60
        while mon.poll() is None and time.monotonic() < end:
            try:
                phases.add(json.loads(hb.read_text())["phase"])
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
        assert mon.wait(timeout=60) == 0, mon.stderr.read()
    finally:
        stop(mon, *([router] if router is not None else []))
    err = mon.stderr.read()
    assert "waiting for a Zenoh router at " + loopback(port) in err
    assert "connected to the Zenoh router" in err
    assert "running" in phases
    data = json.loads(hb.read_text())
    assert data["role"] == "monitor" and data["phase"] == "done" and data["steps"] == 1000
    assert (tmp_path / "out" / "summary.json").exists()
