"""Zenoh transport over real loopback sessions: lockstep exchange, faults, validation, shutdown.

Every session is a peer with multicast scouting off and explicit ``tcp/127.0.0.1`` endpoints.
Agents run either as separate sessions in this process or as subprocesses of this file
(``python tests/test_zenoh_transport.py child ...``); every process a test starts is killed in a
``finally``.  No timing assertions: timeouts only bound how long a broken build can hang.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.transport import FaultShim, codec, keys
from dat_runtime.transport.loopback import free_tcp_ports, loopback
from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

ROOT = Path(__file__).resolve().parents[1]


def _value(agent: int, step: int, n: int) -> np.ndarray:
    return np.arange(n, dtype=float) / 8 + 1000.0 * agent + step


def _path(k: int) -> dict[int, list[int]]:
    return {i: [j for j in (i - 1, i + 1) if 0 <= j < k] for i in range(k)}


def _agent_config(i: int, graph: dict[int, list[int]], ports: list[int]) -> zenoh.Config:
    # each agent listens on its own port and dials its lower-numbered neighbours
    return make_config(
        listen=[loopback(ports[i])],
        connect=[loopback(ports[j]) for j in graph[i] if j < i],
        lease_ms=1000,
    )


@pytest.fixture
def agents() -> Iterator:
    """Factory for in-process agents (own session each), all closed at the end."""
    opened: list[ZenohTransport] = []

    def make(graph: dict[int, list[int]], run: str, n: int = 4, only=None, **kw):
        ports = free_tcp_ports(len(graph))
        out = {}
        for i in sorted(graph) if only is None else only:
            out[i] = ZenohTransport.open(
                _agent_config(i, graph, ports), run=run, agent=i, neighbours=graph[i], n=n, **kw
            )
            opened.append(out[i])
        return out, ports

    try:
        yield make
    finally:
        for t in opened:
            t.close()


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen]]:
    """Subprocesses started by a test; SIGKILLed (if still running) and reaped at the end."""
    started: list[subprocess.Popen] = []
    try:
        yield started
    finally:
        for p in started:
            if p.poll() is None:
                p.kill()
        for p in started:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


def _spawn(procs: list, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "child", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    procs.append(p)
    return p


# -- config --------------------------------------------------------------------------------------


def test_make_config_sets_what_it_is_given() -> None:
    c = make_config(listen=["tcp/127.0.0.1:7001"], connect=["tcp/127.0.0.1:7002"], lease_ms=1000)
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1000
    client = make_config(mode="client", connect=["tcp/127.0.0.1:7002"])
    assert json.loads(client.get_json("connect/retry"))["period_init_ms"] == 100
    assert json.loads(client.get_json("connect/timeout_ms")) == 10_000


def test_make_config_from_file_then_overrides(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7009"] } }')
    c = make_config(config_file=f, mode="peer")
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7009"]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "broker"},
        {"options": {"no/such/key": 1}},
        {"lease_ms": 0},
        {"config_file": "/nonexistent/z.json5"},
    ],
)
def test_make_config_rejects_bad_settings(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        make_config(**kwargs)


# -- lockstep exchange ---------------------------------------------------------------------------


def test_three_agents_in_one_process_exchange_exactly_what_was_sent(agents) -> None:
    graph, n, steps = _path(3), 5, 200
    ts, _ = agents(graph, "inproc3", n=n, timeout=10.0)
    for t in ts.values():
        t.wait_ready(10)
    bad: list = []

    def loop(t: ZenohTransport) -> None:
        for m in range(steps):
            t.publish(m, _value(t.agent, m, n))
            for j, v in t.collect(m).items():
                if v is None or v.tobytes() != _value(j, m, n).tobytes():
                    bad.append((t.agent, j, m))

    threads = [threading.Thread(target=loop, args=(t,)) for t in ts.values()]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert not any(th.is_alive() for th in threads) and not bad
    for t in ts.values():
        for c in t.counters().values():
            assert (c.received, c.lost, c.late, c.invalid) == (steps, 0, 0, 0)


def test_three_agent_subprocesses_exchange_exactly_what_was_sent(procs) -> None:
    ports, steps, n = free_tcp_ports(3), 300, 7
    run = f"sub{os.getpid()}"
    children = [
        _spawn(
            procs,
            "--agent",
            str(i),
            "--k",
            "3",
            "--ports",
            ",".join(map(str, ports)),
            "--run",
            run,
            "--steps",
            str(steps),
            "--n",
            str(n),
        )
        for i in range(3)
    ]
    for p in children:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        report = json.loads(out.strip().splitlines()[-1])
        assert report["bad"] == 0
        for c in report["counters"].values():
            assert (c["received"], c["lost"], c["late"], c["invalid"]) == (steps, 0, 0, 0)


def test_sigkilled_neighbour_is_reported_lost_not_a_hang(procs) -> None:
    graph, n = _path(2), 3
    ports = free_tcp_ports(2)
    run = f"kill{os.getpid()}"
    child = _spawn(
        procs,
        "--agent",
        "1",
        "--k",
        "2",
        "--ports",
        ",".join(map(str, ports)),
        "--run",
        run,
        "--steps",
        "1000000",
        "--n",
        str(n),
    )
    with ZenohTransport.open(
        _agent_config(0, graph, ports), run=run, agent=0, neighbours=[1], n=n, timeout=20.0
    ) as t:
        t.wait_ready(20)
        for m in range(5):
            t.publish(m, _value(0, m, n))
            assert t.collect(m)[1].tobytes() == _value(1, m, n).tobytes()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        # the child may have published one step ahead before it died; then it is gone
        got = []
        for m in range(5, 8):
            t.publish(m, _value(0, m, n))
            got.append(t.collect(m)[1])
        assert got[-1] is None and 1 not in t.alive()
        c = t.counters()[1]
        assert c.received + c.lost == 8 and c.lost >= 2


# -- what the network can do wrong ---------------------------------------------------------------


def _pair(agents, run: str, n: int = 3, **kw):
    ts, _ = agents(_path(2), run, n=n, **kw)
    for t in ts.values():
        t.wait_ready(10)
    return ts[0], ts[1]


def _raw(t: ZenohTransport, payload: bytes) -> None:
    """Put raw bytes on ``t``'s prediction key (as a misbehaving agent would)."""
    t.session.put(
        keys.predicted(t.run, t.agent), payload, congestion_control=zenoh.CongestionControl.BLOCK
    )


def test_invalid_payloads_are_counted_and_discarded(agents) -> None:
    a, b = _pair(agents, "invalid")
    rid = a.run_id
    _raw(b, b"garbage")
    _raw(b, codec.encode_prediction(rid, 0, 0, np.zeros(3)))  # sender id 0 on agent 1's key
    _raw(b, codec.encode_prediction(codec.run_id("other"), 1, 0, np.zeros(3)))  # other run
    _raw(b, codec.encode_prediction(rid, 1, 0, np.zeros(4)))  # wrong n
    _raw(b, codec.encode_prediction(rid, 1, 0, np.array([0.0, np.nan, 1.0])))
    _raw(b, codec.encode_prediction(rid, 1, 5000, np.zeros(3)))  # outside the step window
    _raw(b, codec.encode_prediction(rid, 1, 0, _value(1, 0, 3)))  # same path: same order
    inbox = a.collect(0)
    assert inbox[1].tobytes() == _value(1, 0, 3).tobytes()
    c = a.counters()[1]
    assert (c.invalid, c.received, c.lost) == (6, 1, 0)


def test_future_steps_are_buffered_and_stale_ones_late(agents) -> None:
    a, b = _pair(agents, "order")
    b.publish(2, _value(1, 2, 3))
    b.publish(1, _value(1, 1, 3))
    b.publish(0, _value(1, 0, 3))
    for m in range(3):
        assert a.collect(m)[1].tobytes() == _value(1, m, 3).tobytes()
    b.publish(1, _value(1, 1, 3))  # a stale duplicate
    b.publish(3, _value(1, 3, 3))
    b.publish(3, _value(1, 3, 3))  # a duplicate of a future step
    assert a.collect(3)[1] is not None
    b.publish(4, _value(1, 4, 3))  # per-key FIFO order: the duplicate is in before step 4
    assert a.collect(4)[1] is not None
    c = a.counters()[1]
    assert (c.received, c.late, c.lost, c.invalid) == (5, 2, 0, 0)


def test_silent_live_neighbour_times_out_as_lost(agents) -> None:
    a, b = _pair(agents, "silent", timeout=0.3)
    assert a.collect(0) == {1: None}
    b.publish(0, _value(1, 0, 3))  # too late now
    b.publish(1, _value(1, 1, 3))
    assert a.collect(1)[1] is not None
    c = a.counters()[1]
    assert (c.lost, c.late, c.received) == (1, 1, 1)


def test_realtime_deadline_counts_missing_messages_as_lost(agents) -> None:
    a, b = _pair(agents, "realtime", timeout=30.0)
    assert a.collect(0, deadline=time.monotonic() + 0.2) == {1: None}
    b.publish(1, _value(1, 1, 3))
    assert a.collect(1, deadline=time.monotonic() + 5.0)[1] is not None
    assert a.collect(2, deadline=time.monotonic() - 1.0) == {1: None}  # deadline already past
    c = a.counters()[1]
    assert (c.lost, c.received) == (2, 1)


def _collect_without_waiting_out(t: ZenohTransport, step: int) -> dict:
    """``t.collect(step)`` of a transport whose timeouts are infinite: it returns only if no wait
    ran out.  On a thread, so that a transport that does wait fails the test instead of hanging
    it (the bound is no speed figure: the wait it catches never ends)."""
    got: list[dict] = []
    thread = threading.Thread(target=lambda: got.append(t.collect(step)), daemon=True)
    thread.start()
    thread.join(60)
    assert got, f"collect({step}) is waiting out an infinite timeout"
    return got[0]


def test_closed_neighbour_is_gone_at_once(agents) -> None:
    import math

    a, b = _pair(agents, "closed", timeout=math.inf)
    b.publish(0, _value(1, 0, 3))
    assert a.collect(0)[1] is not None
    b.close()
    assert _collect_without_waiting_out(a, 1) == {1: None}
    assert a.alive() == frozenset()
    c = a.counters()[1]
    assert (c.gone, c.back, c.lost, c.received) == (1, 0, 1, 1)


def test_a_restarted_neighbour_rejoins_and_both_get_back_in_step(agents) -> None:
    """Agent 1 closes (gone) while agent 0 runs on alone to step 20; a new agent-1 transport
    rejoins, learns from agent 0's answer that it is at step 20, and starts at step 5: the steps
    agent 0 is past are not waited for (the timeout is 30 s), the last four come from agent 0's
    answer (recovered), and agent 0 waits for the returning agent only once it is at its step;
    then both are in step again."""
    graph, n, run = _path(2), 3, "rejoin"
    ts, ports = agents(graph, run, n=n, only=[0], timeout=30.0)
    a = ts[0]

    def agent1(**kw) -> ZenohTransport:
        return ZenohTransport.open(
            _agent_config(1, graph, ports),
            run=run,
            agent=1,
            neighbours=[0],
            n=n,
            timeout=30.0,
            **kw,
        )

    with agent1() as b:
        a.wait_ready(10)
        b.wait_ready(10)
        for m in range(3):
            a.publish(m, _value(0, m, n))
            b.publish(m, _value(1, m, n))
            assert a.collect(m)[1].tobytes() == _value(1, m, n).tobytes()
            assert b.collect(m)[0].tobytes() == _value(0, m, n).tobytes()
    for m in range(3, 21):  # agent 1 is gone: not waited for
        a.publish(m, _value(0, m, n))
        assert a.collect(m) == {1: None}
    with agent1(rejoin=True) as b:
        b.wait_ready(10, any_neighbour=True)
        assert b.newest_steps(5.0) == {0: 20}
        b.start_at(5)
        for m in range(5, 21):
            b.publish(m, _value(1, m, n))
            got = b.collect(m)[0]
            assert (got is None) if m < 17 else (got.tobytes() == _value(0, m, n).tobytes()), m
        b.publish(21, _value(1, 21, n))
        a.publish(21, _value(0, 21, n))
        assert a.collect(21)[1].tobytes() == _value(1, 21, n).tobytes()
        assert b.collect(21)[0].tobytes() == _value(0, 21, n).tobytes()
        for m in (22, 23):  # in step again: an ordinary exchange
            a.publish(m, _value(0, m, n))
            b.publish(m, _value(1, m, n))
            assert a.collect(m)[1].tobytes() == _value(1, m, n).tobytes()
            assert b.collect(m)[0].tobytes() == _value(0, m, n).tobytes()
        cb = b.counters()[0]
        assert (cb.lost, cb.recovered, cb.received) == (12, 4, 7)
    ca = a.counters()[1]
    assert (ca.gone, ca.back, ca.received, ca.lost) == (1, 1, 6, 18)


def test_a_message_put_during_an_outage_comes_from_the_answer_however_long_the_wait(agents) -> None:
    """Agent 1 (a bare session here) falls out of step (its token goes and comes back) and agent
    0 waits for its step-3 message.  Long after that collect began, agent 1's step-4 message comes
    on its key: its step-3 one was put while the route was down, and only agent 1's answer to a
    query holds it, a moment later.  Agent 0 waits for that answer from when it learnt that agent 1
    was past step 3, not from when the collect began (which made it give up at once after a router
    restart), and takes the message as recovered."""
    from .conftest import wait_for  # here: this file also runs as a script (its child agents)

    graph, n, run, ask_every = _path(2), 3, "outage", 0.2
    ts, ports = agents(graph, run, n=n, only=[0], timeout=30.0, ask_every=ask_every)
    a = ts[0]
    rid, key = a.run_id, keys.predicted(run, 1)
    latest: list[bytes] = []  # what agent 1 answers with

    def answer(query: zenoh.Query) -> None:
        for payload in list(latest):
            query.reply(keys.latest(run, 1), payload)

    def put(m: int) -> None:
        b.put(key, codec.encode_prediction(rid, 1, m, _value(1, m, n)))

    with zenoh.open(_agent_config(1, graph, ports)) as b:
        queryable = b.declare_queryable(keys.latest(run, 1), answer)
        sub = b.declare_subscriber(keys.predicted(run, 0), lambda _sample: None)
        token = b.liveliness().declare_token(keys.alive(run, 1))
        a.wait_ready(10)
        for m in range(3):
            put(m)
            assert a.collect(m)[1].tobytes() == _value(1, m, n).tobytes()
        token.undeclare()
        wait_for(lambda: 1 not in a.alive(), 10, "agent 1's token to go", every=0.01)
        token = b.liveliness().declare_token(keys.alive(run, 1))
        wait_for(lambda: 1 in a.alive(), 10, "agent 1's token back", every=0.01)  # out of step
        got: dict = {}
        collecting = threading.Thread(target=lambda: got.update(a.collect(3)))
        collecting.start()
        time.sleep(1.5 + 5 * ask_every)  # longer than an answer is waited for
        put(4)
        time.sleep(0.1)
        latest[:] = [codec.encode_prediction(rid, 1, m, _value(1, m, n)) for m in (3, 4)]
        collecting.join(30)
        assert not collecting.is_alive()
        assert got[1].tobytes() == _value(1, 3, n).tobytes()
        assert a.collect(4)[1].tobytes() == _value(1, 4, n).tobytes()  # from the key: in step
        c = a.counters()[1]
        assert (c.received, c.recovered, c.lost, c.late, c.gone, c.back) == (5, 1, 0, 0, 1, 1)
        for entity in (token, sub, queryable):
            entity.undeclare()


def test_a_vanished_neighbour_is_waited_for_and_taken_back_when_it_is_restarted(agents) -> None:
    """With ``vanished_wait`` (lockstep under a supervisor) agent 0 does not run on when agent 1
    closes mid-run: it holds at its step, and the restarted agent 1 rejoins there, so neither
    skips a step of the other (without it agent 0 would give agent 1 up at once)."""
    graph, n, run = _path(2), 3, "vanish"
    kw = dict(timeout=30.0, final_step=10)
    ts, ports = agents(graph, run, n=n, only=[0], vanished_wait=30.0, **kw)
    a = ts[0]

    def agent1(**extra) -> ZenohTransport:
        return ZenohTransport.open(
            _agent_config(1, graph, ports), run=run, agent=1, neighbours=[0], n=n, **kw, **extra
        )

    with agent1() as b:
        a.wait_ready(10)
        b.wait_ready(10)
        for m in range(3):
            a.publish(m, _value(0, m, n))
            b.publish(m, _value(1, m, n))
            assert a.collect(m)[1] is not None and b.collect(m)[0] is not None
    rejoined: dict = {}

    def restarted() -> None:  # a new agent-1 process, a moment later
        time.sleep(0.3)
        with agent1(rejoin=True) as b:
            b.wait_ready(10, any_neighbour=True)
            start = min(b.newest_steps(5.0).values())
            b.start_at(start)
            got = {}
            for m in range(start, 6):
                b.publish(m, _value(1, m, n))
                got[m] = b.collect(m)[0]
            rejoined.update(start=start, got=got, counters=b.counters()[0])

    thread = threading.Thread(target=restarted)
    thread.start()
    try:
        got = {}
        for m in range(3, 6):
            a.publish(m, _value(0, m, n))
            got[m] = a.collect(m)[1]
    finally:
        thread.join(30)
    assert rejoined["start"] == 3
    for m in range(3, 6):
        assert got[m].tobytes() == _value(1, m, n).tobytes(), m
        assert rejoined["got"][m].tobytes() == _value(0, m, n).tobytes(), m
    ca = a.counters()[1]
    assert (ca.back, ca.received, ca.lost) == (1, 6, 0) and ca.gone >= 1  # 2: the last close
    assert rejoined["counters"].recovered == 1  # a's step-3 message, put before it was back


def test_a_neighbour_that_finished_the_run_is_not_waited_for(agents) -> None:
    import math

    a, b = _pair(agents, "finished", timeout=math.inf, vanished_wait=math.inf, final_step=1)
    for m in range(2):
        a.publish(m, _value(0, m, 3))
        b.publish(m, _value(1, m, 3))
        assert a.collect(m)[1] is not None and b.collect(m)[0] is not None
    b.close()
    a.publish(2, _value(0, 2, 3))  # a step past b's last: b is done, not coming back
    assert _collect_without_waiting_out(a, 2) == {1: None}
    c = a.counters()[1]
    assert (c.gone, c.lost, c.received) == (1, 1, 2)


def test_wait_ready_names_the_missing_neighbours(agents) -> None:
    ts, _ = agents(_path(3), "lonely", only=[1])
    with pytest.raises(TransportError, match=r"\[0, 2\]"):
        ts[1].wait_ready(0.3)


def test_shim_over_zenoh_drops_what_core_drops_says(agents) -> None:
    from dat_runtime.core import drops

    a, b = _pair(agents, "shim")
    sa, sb = (FaultShim(t, seed=17, drop_prob=0.5) for t in (a, b))
    key = drops.link_keys(17, 0, 0, 1, "per-link")
    for m in range(60):
        sa.publish(m, _value(0, m, 3))
        sb.publish(m, _value(1, m, 3))
        ga, gb = sa.collect(m)[1], sb.collect(m)[0]
        kept = bool(drops.delivered(key, 0.5, m))
        assert (ga is not None) == (gb is not None) == kept  # per-link: both ends agree
    assert sa.counters()[1].received == 60 and sa.counters()[1].lost == 0


def test_telemetry_and_measurements(agents) -> None:
    ts, _ = agents({0: []}, "telemetry", only=[0], measurements=True)
    t = ts[0]
    with pytest.raises(TransportError, match="telemetry"):
        t.wait_telemetry_ready(0.05)
    sub = t.session.declare_subscriber(
        keys.all_telemetry("telemetry"), zenoh.handlers.FifoChannel(16)
    )
    # what a monitor does: its telemetry subscriber, then its liveliness token
    token = t.session.liveliness().declare_token(keys.monitor_alive("telemetry"))
    try:
        t.wait_telemetry_ready(10)
        t.publish_telemetry(3, np.array([1.0, np.nan]))
        sample = sub.recv()
        assert keys.agent_of(str(sample.key_expr), "telemetry") == 0
        msg = codec.decode(
            sample.payload.to_bytes(),
            kind=codec.Kind.TELEMETRY,
            run=t.run_id,
            sender=0,
            step=3,
            window=0,
        )
        assert msg.values[0] == 1.0 and np.isnan(msg.values[1])
        assert t.acknowledged() == 0

        def ack(begin: int, end: int) -> None:  # the monitor holds steps begin … end − 1
            t.session.put(
                keys.ack("telemetry", 0),
                codec.encode(codec.Kind.ACK, t.run_id, 0, end, t.n, [begin]),
            )

        ack(0, 4)
        assert t.wait_acknowledged(4, 10) == 4
        # a restarted agent (first step 30): its predecessor's steps and a gap do not count
        ack(0, 20)
        assert t.wait_acknowledged(4, 0.2, first=30) == 0
        ack(30, 34)
        assert t.wait_acknowledged(4, 10, first=30) == 4 and t.acknowledged() == 0
        ack(0, 34)  # the gap filled (no gap at all: the run held at the failure)
        assert t.wait_acknowledged(4, 10, first=30) == 4 and t.acknowledged() == 34
    finally:
        token.undeclare()
        sub.undeclare()
    meas = keys.measurement("telemetry", 0)
    block = zenoh.CongestionControl.BLOCK
    t.session.put(
        meas,
        codec.encode(codec.Kind.MEASUREMENT, t.run_id, 0, 0, 0, [2.5]),
        congestion_control=block,
    )
    t.session.put(meas, b"junk", congestion_control=block)
    got: list = []
    for _ in range(1000):  # local delivery is asynchronous: poll until both are in
        t.drain_measurements(lambda s, z: got.append((s, z)))
        if got and t.measurement_invalid:
            break
        time.sleep(0.002)
    assert got == [(0, 2.5)] and t.measurement_invalid == 1


# -- child process -------------------------------------------------------------------------------


def _child(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", type=int, required=True)
    ap.add_argument("--k", type=int, required=True)
    ap.add_argument("--ports", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--n", type=int, required=True)
    a = ap.parse_args(argv)
    graph, ports = _path(a.k), [int(p) for p in a.ports.split(",")]
    cfg = _agent_config(a.agent, graph, ports)
    bad = 0
    with ZenohTransport.open(
        cfg, run=a.run, agent=a.agent, neighbours=graph[a.agent], n=a.n, timeout=20.0
    ) as t:
        t.wait_ready(30)
        for m in range(a.steps):
            t.publish(m, _value(a.agent, m, a.n))
            inbox = t.collect(m)
            if not t.alive():
                break  # every neighbour is gone
            bad += sum(
                v is None or v.tobytes() != _value(j, m, a.n).tobytes() for j, v in inbox.items()
            )
        counters = {str(j): c.as_dict() for j, c in t.counters().items()}
    print(json.dumps({"agent": a.agent, "bad": bad, "counters": counters}), flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        sys.exit(_child(sys.argv[2:]))
    sys.exit(pytest.main([__file__, *sys.argv[1:]]))
