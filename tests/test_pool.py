"""Pooled agents (docs/scaling.md): several agents in one process on one Zenoh session, against
the simulator; bad id sets; a pooled process killed and restarted.

No timing assertions: timeouts only bound how long a broken build can hang.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dat_runtime.core import drops, theory
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError
from dat_runtime.runtime.pool import TELEMETRY_RATE, telemetry_batch
from dat_runtime.runtime.pool_core import PoolCore
from dat_runtime.sim import simulate
from dat_runtime.transport import codec, keys
from dat_runtime.transport.ids import parse_ids, pool_ids, process_slices, slices, span
from dat_runtime.transport.loopback import free_tcp_ports, loopback
from dat_runtime.transport.neighbours import Neighbours
from dat_runtime.transport.pooled import PooledTransport, telemetry_payloads
from dat_runtime.transport.shim import GilbertElliott

from .conftest import paper, stop, wait_for
from .helpers import Lines, children, cli, start, trace

# a geometric graph of N agents (numbered by x coordinate), the paper's drop rate
GEOMETRIC = (
    "algorithm.stages=4",
    "algorithm.epsilon=0.02",
    "reference.initial={kind='uniform', low=0.0, high=10.0, seed=7}",
    "reference.input={kind='zero'}",
)


def _geometric(agents: int, radius: float) -> list[str]:
    return [f"graph={{kind='geometric', agents={agents}, radius={radius}, seed=2}}", *GEOMETRIC]


def _injected_drops(params: Params, seed: int, steps: int) -> list[int]:
    """Per receiving agent, the θ_ij(m) = 0 of its links over steps 0 … steps − 1 (trial 0),
    counted from the keys."""
    counts = []
    for i in range(params.n_agents):
        nbrs = params.neighbours(i)
        keys_ = drops.link_keys(seed, 0, i, np.array([j for j, _ in nbrs]), params.drop_model)
        p = np.array([p for _, p in nbrs])
        counts.append(sum(int((~drops.delivered(keys_, p, m)).sum()) for m in range(steps)))
    return counts


def _agents_reported(stderr: str) -> list[str]:
    """The first words after ``agent`` of each agent process's closing line."""
    return sorted(x.split(":")[0] for x in stderr.splitlines() if " steps at " in x)


# -- the pool's wire ------------------------------------------------------------------------------


def test_a_pools_telemetry_payloads_are_each_agents_own_encoding() -> None:
    """The K telemetry payloads built in one buffer are, byte for byte, what codec.encode makes of
    each agent's values (its records, its counters, its links' rows), NaN included."""
    rng = np.random.default_rng(5)
    b, n, degree = 3, 4, np.array([2, 0, 3, 1])
    k, w = len(degree), n + 2
    records = rng.normal(size=(b, k, w))
    records[1, 2, n] = np.nan  # an unknown reference
    tails = rng.integers(0, 50, size=(k, 5)).astype(np.float64)
    links = rng.integers(0, 50, size=(int(degree.sum()), 3)).astype(np.float64)
    agents, run_id, first = [3, 7, 8, 20], codec.run_id("r"), 41
    got = telemetry_payloads(run_id, agents, n, first, records, tails, links, degree)
    bounds = np.concatenate([[0], np.cumsum(degree)])
    for r, i in enumerate(agents):
        values = np.concatenate(
            [records[:, r].ravel(), tails[r], links[bounds[r] : bounds[r + 1]].ravel()]
        )
        assert got[r] == codec.encode(codec.Kind.TELEMETRY, run_id, i, first, n, values)


def test_a_realtime_pool_lengthens_its_telemetry_batch_to_stay_under_its_message_rate() -> None:
    """K agents send K messages per batch: in realtime a pool's batch is the fewest steps that
    keep it under TELEMETRY_RATE messages per second, and never shorter than configured."""
    assert telemetry_batch(2, 250, "realtime", 100.0) == 10  # 250 / (250 / s · 0.1 s)
    assert telemetry_batch(2, 251, "realtime", 100.0) == 11
    assert telemetry_batch(2, 25, "realtime", 100.0) == 2
    assert telemetry_batch(50, 250, "realtime", 100.0) == 50
    assert telemetry_batch(50, 1000, "lockstep", 100.0) == 50
    for agents, period in [(250, 100.0), (1000, 20.0), (7, 5.0)]:
        every = telemetry_batch(1, agents, "realtime", period)
        assert agents / (every * period / 1000.0) <= TELEMETRY_RATE
        assert every == 1 or agents / ((every - 1) * period / 1000.0) > TELEMETRY_RATE


def test_a_pools_batch_decode_takes_what_the_codec_takes_and_counts_the_rest_invalid() -> None:
    """PooledTransport._take_messages (codec.decode_predictions) hands the rules the same events
    as decoding each payload with the codec: valid ones kept for their step, the rest counted
    invalid."""
    run_id, n = codec.run_id("r"), 3
    rules = Neighbours([1, 2, 3], run_id=run_id, n=n, now=0.0, timeout=1.0)
    rules.begin(5, 0.0)
    good = codec.encode_prediction(run_id, 1, 5, [1.0, 2.0, 3.0])
    wrong_sender = codec.encode_prediction(run_id, 3, 5, [1.0, 2.0, 3.0])
    not_finite = codec.encode_prediction(run_id, 2, 5, [1.0, np.inf, 3.0])
    short = good[:-8]
    ahead = codec.encode_prediction(run_id, 3, 6, [4.0, 5.0, 6.0])
    pool = PooledTransport.__new__(PooledTransport)  # its decoding only, no session
    pool._rules = rules
    pool._run_id, pool._n = run_id, n
    items = [(1, good), (2, wrong_sender), (2, not_finite), (2, short), (3, ahead)]
    assert pool._take_messages(5, items) == {1}
    nb = rules.nb
    assert list(nb[1].pending[5]) == [1.0, 2.0, 3.0] and nb[1].counters.invalid == 0
    assert nb[2].counters.invalid == 3 and not nb[2].pending
    assert list(nb[3].pending[6]) == [4.0, 5.0, 6.0] and nb[3].counters.invalid == 0


# -- id sets -------------------------------------------------------------------------------------


def test_ids_lists_ranges_slices_and_statefulset_ordinals() -> None:
    assert parse_ids("0,4,7-9") == (0, 4, 7, 8, 9)
    assert parse_ids("3-3") == (3,)
    assert span((0, 1, 2, 3, 7, 9, 10)) == "0-3,7,9-10"
    for bad, says in [
        ("1-", "expected ids and ranges"),
        ("a", "expected ids and ranges"),
        ("5-2", "a > b"),
        ("0-3,2-5", "agents 2-3 are listed more than once"),
    ]:
        with pytest.raises(ConfigError, match=says):
            parse_ids(bad)
    with pytest.raises(ConfigError, match=r"agents 10-11 are not in the graph \(agents 0..9\)"):
        pool_ids("8-11", 10)
    assert pool_ids("hostname:4", 10, hostname="agents-1") == (4, 5, 6, 7)
    assert pool_ids("hostname:4", 10, hostname="agents-2") == (8, 9)  # the last slice is short
    with pytest.raises(ConfigError, match="past the graph"):
        pool_ids("hostname:4", 10, hostname="agents-3")
    with pytest.raises(ConfigError, match="no ordinal"):
        pool_ids("hostname:4", 10, hostname="laptop")
    cut = slices(10, 4)
    assert [len(s) for s in cut] == [4, 3, 3]
    assert sorted(i for s in cut for i in s) == list(range(10))
    assert slices(1000, 250) == [tuple(range(250 * p, 250 * p + 250)) for p in range(4)]
    assert process_slices(1, 3) == [(0,), (1,), (2,)]
    cores = len(os.sched_getaffinity(0))
    assert len(process_slices("auto", 100)) == min(cores, 100)


def test_the_agent_command_reports_bad_ids_in_one_line() -> None:
    for args, says in [
        (
            ["--ids", "0-2", "--id", "1"],
            "error: give --id (one agent) or --ids (several), not both",
        ),
        (["--ids", "2-7"], "error: --ids '2-7': agents 4-7 are not in the graph (agents 0..3)"),
        (["--ids", "0,0"], "error: --ids '0,0': agents 0 are listed more than once"),
    ]:
        res = cli("agent", *args, timeout=60)
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().splitlines() == [says]


# -- the pool's computation against the simulator -------------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        (),
        ("network.drop_model='per-direction'",),
        ("network.latency=2",),
        ("network.burst={p_good_to_bad=0.1, p_bad_to_good=0.3}",),
    ],
    ids=["per-link", "per-direction", "latency", "burst"],
)
@pytest.mark.parametrize("dense", [True, False], ids=["dense", "per-link-rows"])
def test_pools_of_unequal_sizes_exchanging_in_memory_equal_the_simulator(overrides, dense) -> None:
    """Pools of 7, 3, 1 and 1 agents of a 12-agent geometric graph, each given only the others'
    predictions of its remote neighbours (some withheld: a lost message), are the simulator's
    trial 0 when nothing is withheld, and differ from it when a message is; with either form of
    the sums over links (PoolCore's ``dense``)."""
    params = paper(*_geometric(12, 0.45), *overrides)
    steps, seed = 150, 11
    burst = params.burst and GilbertElliott(*params.burst)
    pools = [
        PoolCore(params, ids, seed, latency=params.latency, burst=burst, dense=dense)
        for ids in ([0, 1, 2, 3, 5, 8, 9], [4, 6, 7], [10], [11])
    ]
    assert sum(len(p.remote) for p in pools) > 0
    sim = simulate(params, trials=1, steps=steps, seed=seed, engine="numpy")
    x = np.zeros((steps, 12))
    for m in range(steps):
        sent = {}
        for pool in pools:
            x[m, pool.ids] = pool.x[:, -1]
            out = pool.predict(m)
            sent.update({int(i): out[r].copy() for r, i in enumerate(pool.ids)})
        for pool in pools:
            remote = np.array([sent[j] for j in pool.remote])
            pool.decide_and_apply(m, remote, np.ones(len(pool.remote), dtype=bool))
    np.testing.assert_allclose(x, sim.x[:, 0], atol=1e-9, rtol=0)
    # the same run with the remote messages of the first pool withheld at step 40 is another run
    again = [PoolCore(params, p.ids.tolist(), seed, latency=params.latency, burst=burst,
                      dense=dense) for p in pools]  # fmt: skip
    x_again = np.zeros((steps, 12))
    for m in range(steps):
        sent = {}
        for pool in again:
            x_again[m, pool.ids] = pool.x[:, -1]
            out = pool.predict(m)
            sent.update({int(i): out[r].copy() for r, i in enumerate(pool.ids)})
        for pool in again:
            present = np.ones(len(pool.remote), dtype=bool)
            if m == 40 and pool is again[0]:
                present[:] = False
            pool.decide_and_apply(m, np.array([sent[j] for j in pool.remote]), present)
    assert np.abs(x_again - x).max() > 1e-6


# -- runs over Zenoh -----------------------------------------------------------------------------


def test_run_of_100_agents_25_per_process_equals_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "pooled"
    overrides = _geometric(100, 0.2)
    sets = [a for o in overrides for a in ("--set", o)]
    res = cli(
        "run", "--steps", "200", "--seed", "3", *sets, "--agents-per-process", "25",
        "--out", str(out),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    # four processes, named by their first agent, did all the steps
    assert _agents_reported(res.stderr) == ["agent 0", "agent 25", "agent 50", "agent 75"]
    params = paper(*overrides)
    sim = simulate(params, trials=1, steps=200, seed=3)
    got = trace(out, 200)
    np.testing.assert_allclose(got["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r"], sim.r[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got["r_hat"], sim.r_hat[:, 0], atol=1e-9, rtol=0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    net = summary["network"]["per_agent"]
    assert sum(net["lost"]) == 0 and sum(net["invalid"]) == 0 and sum(net["late"]) == 0
    assert net["injected_drops"] == _injected_drops(params, 3, 200)
    degree = [len(params.neighbours(i)) for i in range(100)]
    assert net["received"] == [200 * d for d in degree]


def test_pooled_and_single_agent_processes_mixed_per_direction_equal_the_simulator(
    tmp_path: Path,
) -> None:
    """Processes started by hand: pools of 5 and 2 (not consecutive) agents and three single
    agents, one monitor, per-direction drops; each connects only to the monitor (gossip links
    the rest)."""
    overrides = [*_geometric(10, 0.5), "network.drop_model='per-direction'"]
    params = paper(*overrides)
    steps, seed = 150, 5
    sets = [a for o in [*overrides, f"run.steps={steps}", f"run.seed={seed}"]
            for a in ("--set", o)]  # fmt: skip
    out = tmp_path / "mixed"
    hosts = [["--ids", "0-4"], ["--ids", "5,7"], ["--id", "6"], ["--id", "8"], ["--id", "9"]]
    ports = free_tcp_ports(len(hosts) + 1)
    monitor = start("monitor", *sets, "--out", str(out), "--listen", loopback(ports[0]))
    procs = [monitor]
    try:
        for who, port in zip(hosts, ports[1:], strict=True):
            link = ["--listen", loopback(port), "--connect", loopback(ports[0])]
            procs.append(start("agent", *sets, *who, *link, "--expect-monitor"))
        for p in procs[1:]:
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
        _, err = monitor.communicate(timeout=120)
        assert monitor.returncode == 0, err
    finally:
        stop(*procs)
    sim = simulate(params, trials=1, steps=steps, seed=seed)
    got = trace(out, steps)
    np.testing.assert_allclose(got["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    net = json.loads((out / "summary.json").read_text())["network"]["per_agent"]
    assert net["injected_drops"] == _injected_drops(params, seed, steps)
    assert sum(net["lost"]) == 0


def _tokens(run: str, port: int) -> set[int]:
    """The agents whose liveliness token a session connected to ``port`` sees."""
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([loopback(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        found = set()
        for reply in s.liveliness().get(keys.all_alive(run), timeout=1.0):
            if reply.ok is not None:
                found.add(keys.agent_of(str(reply.ok.key_expr), run))
        return found


def test_two_processes_claiming_one_agent_are_refused_at_start() -> None:
    sets = [a for o in _geometric(10, 0.5) for a in ("--set", o)]
    ports = free_tcp_ports(2)
    first = start("agent", *sets, "--ids", "0-5", "--listen", loopback(ports[0]))
    try:
        wait_for(lambda: _tokens("dat", ports[0]) >= set(range(6)), 60, "the first pool's tokens")
        second = cli("agent", *sets, "--ids", "5-9", "--connect", loopback(ports[0]), timeout=60)
    finally:
        stop(first)
    assert second.returncode == 2, second.stderr
    (line,) = second.stderr.strip().splitlines()
    assert line.startswith("error: agents 5 are already run by another process"), line


def test_an_agent_nobody_hosts_ends_the_start_with_one_line() -> None:
    """Agents 0-4 of 10, with nobody running 5-9: the pool gives up after
    ``runtime.ready_timeout_s`` and names the agents it never saw."""
    sets = [a for o in [*_geometric(10, 0.5), "runtime.ready_timeout_s=3"] for a in ("--set", o)]
    params = paper(*_geometric(10, 0.5))
    unseen = sorted({j for i in range(5) for j, _ in params.neighbours(i)} - set(range(5)))
    res = cli("agent", *sets, "--ids", "0-4", timeout=60)
    assert res.returncode == 2, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("error: agents 0-4: not ready after 3.0 s"), line
    assert f"remote neighbours not seen: {span(unseen)}" in line


# -- faults --------------------------------------------------------------------------------------


def _pool_pid(launcher: int, first: str) -> int | None:
    """The PID of the pooled process of ``--ids FIRST…`` among the launcher's children."""
    for pid in children(launcher):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--ids" in argv and argv[argv.index(b"--ids") + 1].startswith(first.encode()):
            return pid
    return None


def test_a_killed_pool_takes_its_agents_down_and_all_rejoin_after_the_restart(
    tmp_path: Path,
) -> None:
    """A ring of 12 agents in 3 processes of 4; SIGKILL the middle one (agents 4-7) mid-run: the
    processes of agents 3 and 8 see their neighbour go (lockstep: they hold for it), the
    supervisor restarts the process, its 4 agents rejoin at the current step with fresh state, and
    their error comes back under the bound."""
    steps = 3000
    out = tmp_path / "crash"
    run = start(
        "run", "--steps", str(steps), "--seed", "3", "--agents-per-process", "4",
        "--set", "graph={kind='ring', agents=12}", "--set", "init.x=20.0",
        "--set", "reference.initial={kind='uniform', low=0.0, high=4.0, seed=7}",
        "--set", "reference.input={kind='zero'}",
        "--restart", "on-failure", "--max-restarts", "1", "--out", str(out),
    )  # fmt: skip
    try:
        err = Lines(run.stderr)
        assert err.wait_for(lambda x: x.startswith("step "), 180), err.text()
        pid = _pool_pid(run.pid, "4-7")
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        out_lines = Lines(run.stdout)
        run.wait(timeout=600)
        out_lines.until_closed(30)
        err.until_closed(30)
    except subprocess.TimeoutExpired:
        raise AssertionError(err.text()) from None
    finally:
        stop(run)
    assert run.returncode == 0, err.text()
    summary = json.loads((out / "summary.json").read_text())
    faults = summary["faults"]
    by_first = {a["agent"]: a for a in faults["per_agent"]}
    assert sorted(by_first) == [0, 4, 8]  # one entry per process, named by its first agent
    a = by_first[4]
    assert (a["failures"], a["exit_statuses"], a["restarts"], a["finished"]) == (1, [-9], 1, True)
    assert by_first[0]["failures"] == by_first[8]["failures"] == 0
    rejoin = a["rejoined_at"]
    assert 0 < rejoin < steps - 500, rejoin
    t = trace(out, steps)
    x, r = t["x"], t["r"]
    down = [4, 5, 6, 7]
    up = [i for i in range(12) if i not in down]
    assert np.isfinite(x[:, up]).all()
    assert np.isfinite(x[rejoin:, down]).all()  # all four came back at the same step
    net = summary["network"]["per_agent"]
    recorded = np.isfinite(x).sum(axis=0)
    for i in range(12):
        assert net["received"][i] + net["lost"][i] == 2 * recorded[i], (i, net)
    # agent 3's process saw agent 4 go and come back (the faults table names processes by their
    # first agent, and counts the links from that agent)
    assert a["neighbours_saw_gone"] >= 1 and a["neighbours_saw_back"] >= 1, a
    params = paper("graph={kind='ring', agents=12}", "reference.input={kind='zero'}",
                   "reference.initial={kind='uniform', low=0.0, high=4.0, seed=7}")  # fmt: skip
    bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
    error = np.abs(x[:, down] - r.mean(axis=1, where=np.isfinite(r))[:, None])
    assert error[rejoin : rejoin + 5].max() > 3 * bound  # fresh state: x = 20, far from r̄
    assert error[-200:].mean() < bound
