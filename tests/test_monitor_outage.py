"""The monitor's end of an incomplete run (runtime/monitor_service.py ``Monitor._over``): a client
monitor that loses its router sees every agent's token vanish, which is not the end of the run.

The host-process shape of a router container restarted under compose (tests/test_compose.py): the
router is down for longer than the monitor's ``GONE_QUIET_S``, as a container's stop and start
takes, so the time without it must not count as quiet.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from dat_runtime.runtime.monitor_service import GONE_QUIET_S
from dat_runtime.sim import simulate
from dat_runtime.transport.loopback import free_tcp_ports, loopback

from .conftest import paper, stop
from .helpers import Lines, start, trace


def _step_of(line: str) -> int:
    """The step of a monitor progress line ``step K/T ...`` (−1 for another line)."""
    head = line.split("/", 1)[0]
    return int(head[5:]) if head.startswith("step ") and head[5:].isdigit() else -1


def test_a_monitor_back_before_the_agents_waits_for_them(tmp_path: Path) -> None:
    """Lockstep, the paper example's agents and the monitor all clients of one router, which is
    killed mid-run and started again ``GONE_QUIET_S`` + 0.5 s later.  The agents are frozen
    (SIGSTOP) from the kill until the monitor has had time to reconnect, so that their tokens
    come back after it, as they do when their reconnection attempts happen to come later.
    The monitor, which then holds a router, no agent and no telemetry for longer than
    ``GONE_QUIET_S``, waits for them: it records the whole run, equal to the simulator's."""
    steps, seed = 3000, 6
    (port,) = free_tcp_ports(1)
    ep = loopback(port)
    common = ["--zenoh-mode", "client", "--connect", ep, "--set", "runtime.run='outage'"]
    common += ["--set", f"run.steps={steps}", "--set", f"run.seed={seed}"]
    common += ["--set", "runtime.timeout_s=30"]  # the outage is no neighbour's silence
    out = tmp_path / "outage"
    procs: list[subprocess.Popen[str]] = []
    frozen: list[int] = []
    try:
        router = start("router", "--listen", ep, "--announce")
        procs.append(router)
        assert router.stdout.readline().strip() == "READY"
        monitor = start("monitor", *common, "--out", str(out), "--announce")
        procs.append(monitor)
        assert monitor.stdout.readline().strip() == "READY"
        progress = Lines(monitor.stderr)
        agents = [start("agent", "--id", str(i), *common, "--expect-monitor") for i in range(4)]
        procs.extend(agents)
        assert progress.wait_for(lambda x: _step_of(x) >= 300, 240), progress.text()
        router.kill()
        try:
            for a in agents:
                os.kill(a.pid, signal.SIGSTOP)
                frozen.append(a.pid)
            router.wait()
            time.sleep(GONE_QUIET_S + 0.5)
            router = start("router", "--listen", ep, "--announce")
            procs.append(router)
            assert router.stdout.readline().strip() == "READY"
            time.sleep(2.0)  # the monitor's reconnection attempts are at most 1 s apart
            assert monitor.poll() is None, progress.text()  # it did not take this for the end
        finally:
            for pid in frozen:
                os.kill(pid, signal.SIGCONT)
        for a in agents:
            _, stderr = a.communicate(timeout=300)
            assert a.returncode == 0, stderr
        assert monitor.wait(timeout=120) == 0, progress.text()
        progress.until_closed(30)
    finally:
        stop(*procs)
    assert "incomplete run" not in progress.text(), progress.text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["network"]["per_agent"]["lost"] == [0, 0, 0, 0]  # the run paused and resumed
    sim = simulate(paper(), trials=1, steps=steps, seed=seed).x[:, 0]
    np.testing.assert_allclose(trace(out, steps)["x"], sim, atol=1e-9, rtol=0)
