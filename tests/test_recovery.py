"""The monitor survives SIGKILL: its journal keeps what it had assembled, the agents' telemetry
caches give it what it missed, and the trace still equals the simulator's."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.errors import ConfigError
from dat_runtime.runtime import journal as jr
from dat_runtime.runtime import monitor_wire, telemetry
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.sim import simulate
from dat_runtime.transport import LinkCounters, keys

from .conftest import paper, stop
from .helpers import Lines, cli, monitor_pid, no_children_left, start, trace

DIGEST = jr.config_digest({"run": "test"})


def _records(n: int) -> list[jr.Record]:
    return [jr.Record(i % 4, i % 2, bytes([i]) * (40 + i)) for i in range(n)]


def test_journal_round_trip_and_a_torn_tail_is_cut_off(tmp_path: Path) -> None:
    path = tmp_path / jr.NAME
    with jr.Journal(path, DIGEST, resume=False) as j:
        j.append(_records(5))
        j.append(_records(3))
    whole = path.stat().st_size
    # a crash in the middle of a write: only part of the next record reached the file
    torn = jr.Journal(path, DIGEST, resume=True)
    torn.append([jr.Record(1, 0, b"x" * 100)])
    torn.close()
    os.truncate(path, whole + 30)
    with jr.Journal(path, DIGEST, resume=True) as j:
        assert list(j.records()) == _records(5) + _records(3)
        assert j.cut_bytes == 30 and path.stat().st_size == whole
        j.append([jr.Record(2, 1, b"after")])  # appends go on right after the last whole record
    with jr.Journal(path, DIGEST, resume=True) as j:
        assert list(j.records())[-1] == jr.Record(2, 1, b"after") and j.cut_bytes == 0
    # a flipped byte inside a record: that record and everything after it are not trusted
    data = bytearray(path.read_bytes())
    data[60] ^= 0xFF
    path.write_bytes(bytes(data))
    with jr.Journal(path, DIGEST, resume=True) as j:
        assert list(j.records()) == []
    # without resume the journal starts afresh
    with jr.Journal(path, DIGEST, resume=False) as j:
        assert list(j.records()) == [] and path.stat().st_size == 40


def test_journal_of_another_run_is_refused(tmp_path: Path) -> None:
    path = tmp_path / jr.NAME
    jr.Journal(path, DIGEST, resume=False).close()
    with pytest.raises(ConfigError, match="another config"):
        jr.Journal(path, jr.config_digest({"run": "other"}), resume=True)
    path.write_bytes(b"not a journal at all, but long enough to hold a header")
    with pytest.raises(ConfigError, match="not a dat-runtime journal"):
        jr.Journal(path, DIGEST, resume=True)


def test_monitor_keeps_a_journal_it_was_not_told_to_resume_or_replace(tmp_path: Path) -> None:
    out = tmp_path / "j"
    out.mkdir()
    jr.Journal(out / jr.NAME, DIGEST, resume=False).close()
    res = cli("monitor", "--out", str(out), timeout=60)
    assert res.returncode == 2 and "holds a monitor's journal; pass --resume" in res.stderr
    res = cli("monitor", "--out", str(out), "--resume", timeout=60)  # a journal of another run
    assert res.returncode == 2 and "the journal is of a run with another config" in res.stderr
    assert (out / jr.NAME).stat().st_size == 40  # untouched


def test_default_cache_covers_the_run_or_the_outage() -> None:
    cfg = config.load(None, ["run.steps=1001", "runtime.telemetry_every=10"])
    assert config.telemetry_cache_batches(cfg) == 101  # lockstep: the whole run
    rt = ["runtime.clock='realtime'", "runtime.period_ms=20", "runtime.monitor_outage_s=2"]
    cfg = config.load(None, ["run.steps=100000", *rt])
    assert config.telemetry_cache_batches(cfg) == 11  # 2 s = 100 steps = 10 batches, + 1
    cfg = config.load(None, ["runtime.telemetry_cache=7"])
    assert config.telemetry_cache_batches(cfg) == 7


def test_default_telemetry_batch_follows_the_clock() -> None:
    assert config.telemetry_batch(config.load(None, [])) == 50  # lockstep
    assert config.telemetry_batch(config.load(None, ["runtime.telemetry_every=3"])) == 3
    rt = "runtime.clock='realtime'"
    assert config.telemetry_batch(config.load(None, [rt])) == 10  # 0.2 s of 20 ms steps
    assert config.telemetry_batch(config.load(None, [rt, "runtime.period_ms=100"])) == 2
    assert config.telemetry_batch(config.load(None, [rt, "runtime.period_ms=500"])) == 1
    cfg = config.load(None, ["run.steps=1001"])
    assert config.telemetry_cache_batches(cfg) == 21  # the whole run in batches of 50


def test_a_hole_the_subscriber_left_is_asked_for_again() -> None:
    """A monitor that holds agent 0's newest steps but not its first ones (what zenoh-ext's
    subscriber can leave after a resume) gets them with one query of the agent's cache; a hole
    no cache can fill (agent 1 has none) is asked for a bounded number of times."""
    import queue

    import zenoh

    from dat_runtime.transport.loopback import free_tcp_ports, loopback
    from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

    params, run, steps, k = paper(), "refill", 100, 10

    def batch(i: int, s: int) -> np.ndarray:  # agent i's steps s .. s+k-1, x^1 = the step
        d = len(params.neighbours(i))
        records = [telemetry.record(np.full(params.stages, s + m), 1.0, 2.0) for m in range(k)]
        return telemetry.pack(records, LinkCounters(received=d * (s + k)), [(s + k, 0, 0)] * d)

    (port,) = free_tcp_ports(1)
    agent = ZenohTransport.open(  # its telemetry is stamped: tells what came from a cache
        make_config(listen=[loopback(port)]),
        run=run,
        agent=0,
        neighbours=[],
        n=params.stages,
    )
    session = None
    try:
        for s in range(0, steps, k):  # published before anyone subscribes: only in the cache
            agent.publish_telemetry(s, batch(0, s))
        session = zenoh.open(make_config(connect=[loopback(port)]))
        end = time.monotonic() + 30
        while not list(session.liveliness().get(keys.alive(run, 0), timeout=1.0)):
            assert time.monotonic() < end, "the agent's token was not seen"
        asm = TraceAssembler(params, steps)
        for s in range(50, steps, k):  # the live part; steps 0-49 are the hole
            assert asm.add(0, s, batch(0, s)) == k
        assert asm.add(1, 90, batch(1, 90)) == k  # agent 1: steps 90-99 only, and no cache
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        refill = monitor_wire.Refill(
            session, asm, run, inbox.put, after_s=0.1, every_s=0.2, tries=3
        )
        tally = monitor_wire.Tally()
        intake = monitor_wire.Intake(asm, run, time.time(), tally)
        end = time.monotonic() + 30
        # agent 0 until its hole is filled (again if the answer takes longer than every_s),
        # agent 1 its three tries
        while asm.held()[0][0] != 0 or refill.asked(1) < 3:
            assert time.monotonic() < end, (asm.held(), refill.queries)
            refill.check(time.monotonic())
            try:
                sample = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            intake.take(sample)
        asked_0 = refill.asked(0)
        time.sleep(0.5)
        refill.check(time.monotonic())
        # nothing more: agent 0 has no hole, agent 1 had its tries
        assert refill.asked(0) == asked_0 >= 1 and refill.asked(1) == 3
        assert refill.queries == asked_0 + 3
        begin, end_ = asm.held()
        assert (begin[0], end_[0]) == (0, steps) and asm.have[:, 0].all()
        assert tally.recovered == 50  # the 5 batches of the hole (the rest were duplicates)
        np.testing.assert_array_equal(asm.stages[:, 0, 0], np.arange(steps))
        assert (begin[1], end_[1]) == (90, steps)
    finally:
        if session is not None:
            session.close()
        agent.close()


def _check_against_the_simulator(out: Path, steps: int, seed: int) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["network"]["missing_telemetry"] == 0
    got = trace(out)
    assert len(got["x"]) == steps * 4 and np.isfinite(got["x"]).all()
    sim = simulate(paper(), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(got["x"].reshape(steps, 4), sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r_hat"].reshape(steps, 4), sim.r_hat[:, 0], atol=1e-9, rtol=0)
    return summary


def test_run_survives_a_monitor_killed_mid_run(tmp_path: Path) -> None:
    """``dat-runtime run``: SIGKILL the monitor once it has journaled part of the run; the
    launcher restarts it and the trace still has every step of every agent."""
    steps, seed, out = 3000, 17, tmp_path / "run"
    args = ["run", "--steps", str(steps), "--seed", str(seed), "--out", str(out)]
    proc = start(*args)
    try:
        journal = out / jr.NAME
        end = time.monotonic() + 120
        # a few batches in (the journal grows by ~1.1 kB a batch), far from the end (~1.3 MB)
        while not (journal.exists() and journal.stat().st_size > 20_000):
            assert proc.poll() is None and time.monotonic() < end, proc.communicate()
            time.sleep(0.02)
        pid = monitor_pid(out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "the monitor exited with status -9; restarting it" in stderr
    assert json.loads((out / "summary.json").read_text())["complete"] is True, stderr
    summary = _check_against_the_simulator(out, steps, seed)
    rec = summary["recovery"]
    print(f"run, monitor killed mid-run: {rec}")  # the figures, for -s
    assert rec["monitor_starts"] >= 2
    assert rec["records_from_journal"] > 0  # what the killed monitor had was kept
    assert rec["records_recovered"] > 0  # and what it missed came from the agents' caches
    assert "recovered from the" in stdout
    no_children_left(out)


def _monitor_down_until_the_agents_are_done(out: Path, steps: int, seed: int, *sets: str) -> dict:
    """Agents and monitor as separate processes: the monitor is SIGKILLed early and stays down
    until every agent has done all its steps (they do not wait for it), then it is started again
    with ``--resume``.  Returns the summary the restarted monitor wrote."""
    from dat_runtime.transport.loopback import free_tcp_ports, loopback

    ports = free_tcp_ports(5)
    mon_ep, agent_ep = loopback(ports[0]), [loopback(p) for p in ports[1:]]
    common = ["--set", f"run.steps={steps}", "--set", f"run.seed={seed}"]
    common += [arg for kv in sets for arg in ("--set", kv)]
    monitor_args = ["monitor", *common, "--listen", mon_ep, "--out", str(out)]

    procs: list[subprocess.Popen[str]] = []
    waiting: list[str] = []
    done_steps = threading.Event()

    def note(line: str) -> None:
        if "steps done, the monitor holds" in line:
            waiting.append(line)
            if len(waiting) == 4:
                done_steps.set()

    readers: list[Lines] = []

    def agents_said() -> str:
        return "\n".join(r.text() for r in readers)

    try:
        mon = start(*monitor_args, "--announce", stdin=subprocess.DEVNULL)
        procs.append(mon)
        assert mon.stdout.readline().strip() == "READY", mon.stderr.read()
        for i in range(4):
            args = ["agent", "--id", str(i), *common, "--listen", agent_ep[i], "--connect", mon_ep]
            args += [arg for j in range(i) for arg in ("--connect", agent_ep[j])]
            procs.append(start(*args, "--expect-monitor", stdin=subprocess.DEVNULL))
            readers.append(Lines(procs[-1].stderr, on_line=note))
        journal = out / jr.NAME
        end = time.monotonic() + 120
        while not (journal.exists() and journal.stat().st_size > 5_000):
            assert mon.poll() is None and time.monotonic() < end, mon.stderr.read()
            time.sleep(0.01)
        mon.kill()
        mon.wait()
        held_at_kill = journal.stat().st_size
        # the agents run to the end with no monitor, then wait for its receipt
        assert done_steps.wait(120), agents_said()
        assert all(p.poll() is None for p in procs[1:]), agents_said()
        connect = [arg for ep in agent_ep for arg in ("--connect", ep)]
        restarted = start(*monitor_args, "--resume", *connect, stdin=subprocess.DEVNULL)
        procs.append(restarted)
        for p in procs[1:5]:
            assert p.wait(timeout=90) == 0, agents_said()
        assert restarted.wait(timeout=60) == 0, restarted.stderr.read()
    finally:
        stop(*procs, grace_s=10)
        for r in readers:
            r.until_closed(10)
    assert held_at_kill < (out / jr.NAME).stat().st_size
    return json.loads((out / "summary.json").read_text())


def test_monitor_down_while_the_agents_finish_then_resumed(tmp_path: Path) -> None:
    """Restarted with ``--resume`` after the agents are done, the monitor gets every step it
    did not journal from the agents' caches."""
    steps, seed, out = 1500, 5, tmp_path / "hand"
    _monitor_down_until_the_agents_are_done(out, steps, seed, "runtime.monitor_outage_s=60")
    summary = _check_against_the_simulator(out, steps, seed)
    rec = summary["recovery"]
    print(f"separate processes, monitor down until the agents were done: {rec}")
    assert rec["monitor_starts"] == 2 and rec["records_from_journal"] > 0
    # the agents had done every step before the monitor came back: all it had not journaled
    # was published while it was down, and came from the caches
    assert rec["records_from_journal"] + rec["records_recovered"] == steps * 4


def test_the_cache_is_bounded_and_what_it_dropped_is_reported(tmp_path: Path) -> None:
    """With ``runtime.telemetry_cache = 3`` a monitor that comes back after the agents are done
    gets only their last 3 batches; the rest is reported missing, and every agent still exits
    (after ``monitor_outage_s``)."""
    steps, seed, out = 600, 5, tmp_path / "bounded"
    sets = (
        "runtime.telemetry_cache=3",
        "runtime.monitor_outage_s=15",
        "runtime.telemetry_every=10",
    )
    summary = _monitor_down_until_the_agents_are_done(out, steps, seed, *sets)
    rec, net = summary["recovery"], summary["network"]
    print(f"cache of 3 batches: {rec}, missing {net['missing_telemetry']}")
    assert rec["telemetry_cache_batches"] == 3
    assert 0 < rec["records_recovered"] <= 4 * 3 * 10  # 4 agents × 3 batches × 10 steps
    assert summary["complete"] is False
    got = rec["records_from_journal"] + rec["records_recovered"]
    assert net["missing_telemetry"] == steps * 4 - got
    # what did arrive is right: the newest steps equal the simulator's
    x = trace(out)["x"].reshape(steps, 4)
    sim = simulate(paper(), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(x[-30:], sim.x[-30:, 0], atol=1e-9, rtol=0)
    no_children_left(out)
