"""Several hosts on one machine: network namespaces joined by a bridge, a router host, four agent
hosts and a monitor host, each with its own address.  The paper example runs across them through
the router (agents and monitor in Zenoh client mode), and the trace equals the simulator's.  Then
one agent host's link is cut mid-run and restored: the run finishes, the outage shows as lost
messages, and the agents that stayed up miss no step.

Needs root and ``ip`` (iproute2); the namespaces and every process are removed afterwards, also when
the test fails.  The addresses exist only inside the namespaces this test creates.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.sim import simulate

from .conftest import paper, stop
from .helpers import Lines, require, start, trace


@pytest.fixture(autouse=True)
def _root_and_iproute2() -> None:
    require(os.geteuid() == 0 and shutil.which("ip") is not None, "root and ip (iproute2)")


SUBNET = "10.231.77"  # only inside this test's own namespaces
HOSTS = {"router": 10, "monitor": 11, "a0": 20, "a1": 21, "a2": 22, "a3": 23}


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def hosts() -> Iterator[dict[str, str]]:
    tag = f"dat{os.getpid() % 100000}"
    switch = f"{tag}sw"
    made: list[str] = []
    try:
        _ip("netns", "add", switch)
        made.append(switch)
        _ip("-n", switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", switch, "link", "set", "br0", "up")
        addresses = {}
        for name, last in HOSTS.items():
            ns = f"{tag}{name}"
            _ip("netns", "add", ns)
            made.append(ns)
            host_end, switch_end = f"{tag}{last}h", f"{tag}{last}s"
            _ip("link", "add", host_end, "type", "veth", "peer", "name", switch_end)
            _ip("link", "set", host_end, "netns", ns)
            _ip("link", "set", switch_end, "netns", switch)
            _ip("-n", switch, "link", "set", switch_end, "master", "br0")
            _ip("-n", switch, "link", "set", switch_end, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", host_end, "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{SUBNET}.{last}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            addresses[name] = ns
        yield addresses
    finally:
        for ns in made:  # deleting a namespace removes its veth ends too
            for pid in subprocess.run(
                ["ip", "netns", "pids", ns], capture_output=True, text=True
            ).stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _start(ns: str, *args: str) -> subprocess.Popen[str]:
    """``python -m dat_runtime ARGS`` on host (network namespace) ``ns``."""
    return start(*args, under=("ip", "netns", "exec", ns))


def test_paper_example_across_six_hosts_equals_the_simulator(
    hosts: dict[str, str], tmp_path: Path
) -> None:
    router_ep = f"tcp/{SUBNET}.{HOSTS['router']}:7447"
    out = tmp_path / "multihost"
    common = [
        "--zenoh-mode",
        "client",
        "--connect",
        router_ep,
        "--set",
        "run.steps=300",
        "--set",
        "run.seed=12",
    ]
    procs: list[subprocess.Popen[str]] = []
    try:
        router = _start(hosts["router"], "router", "--listen", router_ep, "--announce")
        procs.append(router)
        assert router.stdout.readline().strip() == "READY", router.stderr.read()
        monitor = _start(hosts["monitor"], "monitor", *common, "--out", str(out), "--announce")
        procs.append(monitor)
        assert monitor.stdout.readline().strip() == "READY", monitor.stderr.read()
        agents = [
            _start(hosts[f"a{i}"], "agent", "--id", str(i), *common, "--expect-monitor")
            for i in range(4)
        ]
        procs.extend(agents)
        for a in agents:
            assert a.wait(timeout=180) == 0, a.stderr.read()
        assert monitor.wait(timeout=60) == 0, monitor.stderr.read()
    finally:
        stop(*procs, grace_s=10)
    x = trace(out, 300)["x"]
    sim = simulate(paper(), trials=1, steps=300, seed=12)
    np.testing.assert_allclose(x, sim.x[:, 0], atol=1e-9, rtol=0)


def test_a_cut_link_shows_as_lost_messages_and_the_others_miss_no_step(
    hosts: dict[str, str], tmp_path: Path
) -> None:
    """Agent host a2's link goes down mid-run for longer than the session lease, then comes back.

    Its neighbours take a2 for gone after the lease and go on; a2, cut off from the router, holds;
    after the link is back a2 reconnects, is behind, and runs up to the others without waiting
    for the messages of the outage while they wait for it (the lockstep resynchronisation of
    transport.zenoh_transport), so neither side waits out its timeout on the other at the steps
    after the partition heals.
    """
    import json
    import time

    router_ep = f"tcp/{SUBNET}.{HOSTS['router']}:7447"
    out = tmp_path / "outage"
    steps = 3000
    common = [
        "--zenoh-mode",
        "client",
        "--connect",
        router_ep,
        "--set",
        f"run.steps={steps}",
        "--set",
        "run.seed=5",
    ]
    procs: list[subprocess.Popen[str]] = []
    try:
        router = _start(hosts["router"], "router", "--listen", router_ep, "--announce")
        procs.append(router)
        assert router.stdout.readline().strip() == "READY", router.stderr.read()
        monitor = _start(hosts["monitor"], "monitor", *common, "--out", str(out), "--announce")
        procs.append(monitor)
        assert monitor.stdout.readline().strip() == "READY", monitor.stderr.read()
        progress = Lines(monitor.stderr)
        agents = [
            _start(hosts[f"a{i}"], "agent", "--id", str(i), *common, "--expect-monitor")
            for i in range(4)
        ]
        procs.extend(agents)
        assert progress.wait_for(lambda line: line.startswith("step "), 120), progress.text()
        _ip("-n", hosts["a2"], "link", "set", "eth0", "down")
        time.sleep(6.0)  # longer than the 3 s lease: a2 is gone for its neighbours
        _ip("-n", hosts["a2"], "link", "set", "eth0", "up")
        for a in agents:
            assert a.wait(timeout=240) == 0, a.stderr.read()
        assert monitor.wait(timeout=120) == 0
    finally:
        stop(*procs, grace_s=10)
    summary = json.loads((out / "summary.json").read_text())
    lost = summary["network"]["per_agent"]["lost"]
    print(f"outage: lost per agent {lost}, steps recorded {summary['steps_recorded']}")
    assert lost[1] > 0 and lost[3] > 0  # a2's neighbours counted its outage as lost messages
    assert lost[0] == 0  # agent 0's only neighbour, agent 1, stayed up
    assert summary["steps_recorded"] == steps
    x = trace(out, steps)["x"]
    for i in (0, 1, 3):  # the agents that stayed up are in every step
        assert np.isfinite(x[:, i]).all(), i
