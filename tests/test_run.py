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

from .conftest import paper, stop


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dat_runtime", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def start(*args: str) -> subprocess.Popen[str]:
    """``python -m dat_runtime ARGS`` in the background, stdout and stderr piped."""
    return subprocess.Popen(
        [sys.executable, "-m", "dat_runtime", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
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
    # every directed link's step-m message was either received in time or lost (late ones are
    # first counted lost); the shim's θ is drawn whatever the network did
    assert sum(net["received"]) + sum(net["lost"]) == 600
    assert summary["network"]["missing_telemetry"] == 0
    assert "lost" in res.stdout
    _no_children_left(out)


def test_external_sensor_agents_track_the_published_average(tmp_path: Path) -> None:
    """A separate program publishes z_i on the documented keys; the agents track their average."""
    import threading
    import time

    import zenoh

    from dat_runtime.core import theory
    from dat_runtime.testing import free_tcp_ports, loopback
    from dat_runtime.transport import codec, keys
    from dat_runtime.transport.zenoh_transport import make_config

    refs = np.array([1.0, 2.0, 3.0, 4.0])
    run, out = "external", tmp_path / "ext"
    (port,) = free_tcp_ports(1)
    stop = threading.Event()
    sent = [0]
    with zenoh.open(make_config(listen=[loopback(port)])) as session:
        pubs = [session.declare_publisher(keys.measurement(run, i)) for i in range(4)]

        def sensor_gateway() -> None:
            rng, seq = np.random.default_rng(0), 0
            while not stop.is_set():
                for i, pub in enumerate(pubs):
                    z = refs[i] + 0.1 * rng.normal()
                    pub.put(codec.encode(codec.Kind.MEASUREMENT, codec.run_id(run), i, seq, 0, [z]))
                seq += 1
                sent[0] = seq
                time.sleep(0.002)

        feeder = threading.Thread(target=sensor_gateway)
        feeder.start()
        try:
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
        finally:
            stop.set()
            feeder.join()
    assert res.returncode == 0, res.stderr
    assert sent[0] > 100
    got = _trace(out)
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
    _no_children_left(out)


@pytest.mark.parametrize("whole_group", [False, True])
def test_ctrl_c_stops_every_process_and_keeps_what_was_recorded(
    tmp_path: Path, whole_group: bool
) -> None:
    """SIGINT to the launcher alone, or to its whole process group as a terminal's Ctrl-C does."""
    import os
    import signal
    import threading

    out = tmp_path / "interrupted"
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "dat_runtime", "run", "--steps", "1000000"),
            *("--out", str(out)),  # telemetry in the default batches (50 steps)
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    err_lines: list[str] = []
    progressing = threading.Event()

    def read_stderr() -> None:
        for line in proc.stderr:
            err_lines.append(line)
            if line.startswith("step "):  # the monitor's progress: steps are being recorded
                progressing.set()

    reader = threading.Thread(target=read_stderr)
    reader.start()
    try:
        assert progressing.wait(90), "".join(err_lines)
        if whole_group:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 130, "".join(err_lines)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        reader.join(10)
    assert any("stopped" in line for line in err_lines)
    assert not any("Traceback" in line for line in err_lines), "".join(err_lines)
    _no_children_left(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["complete"] is False
    recorded = summary["steps_recorded"]
    assert recorded > 0
    # the agents sent their last, partial batch as they stopped, and the monitor kept it: every
    # agent's steps are there without a hole up to the one it stopped at.  In lockstep an agent
    # is at most one step ahead of each neighbour, so they stop within the graph's diameter
    # (3 here) of each other (the bound allows one more)
    x = _trace(out)["x"].reshape(recorded, 4)
    held = np.isfinite(x)
    last = [int(np.flatnonzero(held[:, i])[-1]) + 1 for i in range(4)]
    assert all(held[: last[i], i].all() for i in range(4)), last
    assert max(last) == recorded and min(last) >= recorded - 4, last


def _agents_running(out: Path) -> int:
    found = subprocess.run(
        ["pgrep", "-f", f"dat_runtime agent {out}"], capture_output=True, text=True
    )
    return len(found.stdout.split())


def test_router_starts_announces_and_stops_on_sigterm() -> None:
    import signal

    from dat_runtime.testing import free_tcp_ports, loopback

    (port,) = free_tcp_ports(1)
    proc = start("router", "--listen", loopback(port), "--announce")
    try:
        assert proc.stdout.readline().strip() == "READY"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_run_across_a_router_in_client_mode(tmp_path: Path) -> None:
    """Agents and the monitor as Zenoh clients of a Python router: the trace equals the sim."""

    from dat_runtime.testing import free_tcp_ports, loopback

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
    got = _trace(out)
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
