"""``dat-runtime run``: real agent processes over Zenoh on loopback, against the simulator."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.core import drops
from dat_runtime.core.params import Params
from dat_runtime.sim import simulate

from .conftest import paper, stop
from .helpers import Lines, cli, flood, no_children_left, start, trace


def _injected_drops(params: Params, seed: int, steps: int) -> list[int]:
    """Per receiving agent, how many θ_ij(m) = 0 its links draw over steps 0 … steps − 1: the
    counter-based draws of trial 0 (eq3-2), counted here from the keys."""
    counts = []
    for i in range(params.n_agents):
        nbrs = params.neighbours(i)
        keys = drops.link_keys(seed, 0, i, np.array([j for j, _ in nbrs]), params.drop_model)
        p = np.array([p for _, p in nbrs])
        counts.append(sum(int((~drops.delivered(keys, p, m)).sum()) for m in range(steps)))
    return counts


def _network_line(stdout: str) -> dict[str, int]:
    """The figures of the ``network: injected drops A, lost B, late C, invalid D; …`` line."""
    (line,) = [x for x in stdout.splitlines() if x.startswith("network: ")]
    figures = line.removeprefix("network: ").replace(";", ",").split(", ")
    return {name: int(value) for name, value in (f.rsplit(" ", 1) for f in figures)}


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
    got = trace(out)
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
    assert net["injected_drops"] == _injected_drops(params, 17, 300)
    no_children_left(out)


def test_realtime_run_completes_and_reports_drops(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    res = cli(
        "run", "--steps", "100", "--clock", "realtime", "--period-ms", "20", "--out", str(out)
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["clock"] == "realtime" and summary["complete"] is True
    net = summary["network"]["per_agent"]
    # the shim's θ is drawn whatever the network did: the injected drops are the seed's own
    assert net["injected_drops"] == _injected_drops(paper(), 0, 100)
    # every directed link's step-m message was either received in time or lost (late ones are
    # first counted lost); most are received
    assert sum(net["received"]) + sum(net["lost"]) == 600
    assert sum(net["lost"]) < 300, net
    assert summary["network"]["missing_telemetry"] == 0
    printed = _network_line(res.stdout)
    assert printed["injected drops"] == sum(net["injected_drops"])
    assert (printed["lost"], printed["late"]) == (sum(net["lost"]), sum(net["late"]))
    assert printed["invalid"] == sum(net["invalid"]) and printed["missing telemetry"] == 0
    no_children_left(out)


def test_external_sensor_agents_track_the_published_average(tmp_path: Path) -> None:
    """A separate program publishes z_i on the documented keys; the agents track their average."""
    import zenoh

    from dat_runtime.core import theory
    from dat_runtime.transport import codec, keys
    from dat_runtime.transport.loopback import free_tcp_ports, loopback
    from dat_runtime.transport.zenoh_transport import make_config

    refs = np.array([1.0, 2.0, 3.0, 4.0])
    run, out = "external", tmp_path / "ext"
    (port,) = free_tcp_ports(1)
    rng = np.random.default_rng(0)
    with zenoh.open(make_config(listen=[loopback(port)])) as session:
        pubs = [session.declare_publisher(keys.measurement(run, i)) for i in range(4)]

        def sensor_gateway(seq: int) -> None:
            for i, pub in enumerate(pubs):
                z = refs[i] + 0.1 * rng.normal()
                pub.put(codec.encode(codec.Kind.MEASUREMENT, codec.run_id(run), i, seq, 0, [z]))

        with flood(sensor_gateway, pause_s=0.002) as sent:
            res = cli(
                "run",
                "--steps",
                "1500",
                "--set",
                "runtime.sensor='external'",
                "--set",
                f"runtime.run='{run}'",
                "--set",
                "reference.psi=0.01",
                "--set",
                "reference.phi=0.0001",
                "--connect",
                loopback(port),
                "--out",
                str(out),
            )
    assert res.returncode == 0, res.stderr
    assert sent[0] > 100
    got = trace(out)
    assert np.isnan(got["r"]).all()  # the true reference is unknown to the agents
    r_hat = got["r_hat"].reshape(1500, 4)
    np.testing.assert_allclose(r_hat[-500:].mean(axis=0), refs, atol=0.1)
    # the last stage sits where lem4 puts it for r* = the published references
    params = paper(
        "reference.psi=0.01",
        "reference.phi=0.0001",
        f"reference.initial={refs.tolist()}",
        "reference.input={kind='zero'}",
    )
    x_star = theory.lemma4(params)[-1]
    x_n = got["x"].reshape(1500, 4)
    np.testing.assert_allclose(x_n[-500:].mean(axis=0), x_star, atol=0.15)
    no_children_left(out)


@pytest.mark.parametrize("whole_group", [False, True])
def test_ctrl_c_stops_every_process_and_keeps_what_was_recorded(
    tmp_path: Path, whole_group: bool
) -> None:
    """SIGINT to the launcher alone, or to its whole process group as a terminal's Ctrl-C does."""
    import os
    import signal

    out = tmp_path / "interrupted"
    # telemetry in the default batches (50 steps)
    proc = start("run", "--steps", "1000000", "--out", str(out), new_session=True)
    err = Lines(proc.stderr)
    try:
        # the monitor's progress: steps are being recorded
        assert err.wait_for(lambda line: line.startswith("step "), 90), err.text()
        if whole_group:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130, err.text()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        err.until_closed(10)
    assert any("stopped" in line for line in err.lines)
    assert not any("Traceback" in line for line in err.lines), err.text()
    no_children_left(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["complete"] is False
    recorded = summary["steps_recorded"]
    assert recorded > 0
    # the agents sent their last, partial batch as they stopped, and the monitor kept it: every
    # agent's steps are there without a hole up to the one it stopped at.  In lockstep an agent
    # is at most one step ahead of each neighbour, so they stop within the graph's diameter
    # (3 here) of each other (the bound allows one more)
    x = trace(out)["x"].reshape(recorded, 4)
    held = np.isfinite(x)
    last = [int(np.flatnonzero(held[:, i])[-1]) + 1 for i in range(4)]
    assert all(held[: last[i], i].all() for i in range(4)), last
    assert max(last) == recorded and min(last) >= recorded - 4, last


def test_router_starts_announces_and_stops_on_sigterm() -> None:
    import signal

    from dat_runtime.transport.loopback import free_tcp_ports, loopback

    (port,) = free_tcp_ports(1)
    proc = start("router", "--listen", loopback(port), "--announce")
    try:
        assert proc.stdout.readline().strip() == "READY"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        stop(proc, grace_s=0)


def test_run_across_a_router_in_client_mode(tmp_path: Path) -> None:
    """Agents and the monitor as Zenoh clients of a Python router: the trace equals the sim."""

    from dat_runtime.transport.loopback import free_tcp_ports, loopback

    (port,) = free_tcp_ports(1)
    router = start("router", "--listen", loopback(port), "--announce")
    procs: list[subprocess.Popen[str]] = []
    out = tmp_path / "routed"
    try:
        assert router.stdout.readline().strip() == "READY"
        common = [
            "--zenoh-mode",
            "client",
            "--connect",
            loopback(port),
            "--set",
            "run.steps=120",
            "--set",
            "run.seed=4",
        ]
        mon = start("monitor", *common, "--out", str(out), "--announce")
        procs.append(mon)
        assert mon.stdout.readline().strip() == "READY"
        for i in range(4):
            procs.append(start("agent", "--id", str(i), *common, "--expect-monitor"))
        for p in procs[1:]:
            assert p.wait(timeout=120) == 0, p.stderr.read()
        assert mon.wait(timeout=60) == 0, mon.stderr.read()
    finally:
        for p in [*procs, router]:
            stop(p, grace_s=10)
    got = trace(out)
    sim = simulate(paper(), trials=1, steps=120, seed=4)
    np.testing.assert_allclose(got["x"].reshape(120, 4), sim.x[:, 0], atol=1e-9, rtol=0)


def test_agent_and_monitor_reject_bad_input() -> None:
    res = cli("agent", "--id", "9")
    assert res.returncode == 2 and "error: --id 9: the graph has agents 0..3" in res.stderr
    res = cli("agent", "--id", "0", "--set", "runtime.run='a/b'")
    assert res.returncode == 2 and "run name 'a/b' contains forbidden characters" in res.stderr
    res = cli("monitor", "--zenoh-mode", "router", "--out", "/nonexistent-never-created")
    assert res.returncode == 2 and "--zenoh-mode 'router': expected peer or client" in res.stderr
    assert not Path("/nonexistent-never-created").exists()  # nothing was created for a bad call
