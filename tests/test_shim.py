"""Fault shim and in-process transport: identity at p = 0, reproducible θ, drop rates, latency."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dat_runtime.core import drops
from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.transport import FaultShim, GilbertElliott, InProcessHub, Transport, total
from dat_runtime.transport.shim import BurstChannel

STAR = {0: [1, 2, 3, 4], 1: [0], 2: [0], 3: [0], 4: [0]}
PATH = {0: [1], 1: [0, 2], 2: [1, 3], 3: [2]}


def _value(agent: int, step: int, n: int = 3) -> np.ndarray:
    return np.arange(n, dtype=float) + 1000.0 * agent + step


def _run(graph, steps: int, wrap=None, n: int = 3):
    """Lockstep over an in-process hub; returns inboxes[m][i] and the transports."""
    hub = InProcessHub(graph, n=n)
    ts: list[Transport] = [hub.transport(i) for i in sorted(graph)]
    if wrap is not None:
        ts = [wrap(t) for t in ts]
    out = []
    for m in range(steps):
        for t in ts:
            t.publish(m, _value(t.agent, m, n))
        out.append({t.agent: t.collect(m) for t in ts})
    return out, ts


# -- in-process transport ------------------------------------------------------------------------


def test_inprocess_lockstep_delivers_exactly_what_was_sent() -> None:
    out, ts = _run(PATH, 20)
    for m, inboxes in enumerate(out):
        for i, inbox in inboxes.items():
            assert sorted(inbox) == PATH[i]
            for j, v in inbox.items():
                np.testing.assert_array_equal(v, _value(j, m))
    assert all(c.received == 20 and c.lost == 0 for t in ts for c in t.counters().values())


def test_inprocess_closed_neighbour_is_lost_and_unpublished_one_is_an_error() -> None:
    hub = InProcessHub(PATH, n=3)
    ts = [hub.transport(i) for i in range(4)]
    ts[0].publish(0, _value(0, 0))
    ts[2].close()
    inbox = ts[1].collect(0)
    assert inbox[2] is None and inbox[0] is not None
    assert ts[1].counters()[2].lost == 1
    assert ts[3].collect(1) == {2: None}  # a gone neighbour is never waited for
    with pytest.raises(TransportError, match="lockstep"):
        ts[1].collect(1)  # live neighbour 0 has not published step 1


def test_inprocess_invalid_prediction_is_counted_not_raised() -> None:
    hub = InProcessHub(PATH, n=3)
    ts = [hub.transport(i) for i in range(4)]
    for t in ts:
        t.publish(0, _value(t.agent, 0))
    ts[0].publish(1, np.array([1.0, np.nan, 2.0]))
    ts[2].publish(1, np.zeros(4))  # wrong n
    for t in (ts[1], ts[3]):
        t.publish(1, _value(t.agent, 1))
    for t in ts:
        t.collect(0)
    inbox = ts[1].collect(1)
    assert inbox == {0: None, 2: None}
    assert {j: c.invalid for j, c in ts[1].counters().items()} == {0: 1, 2: 1}


def test_inprocess_threads_wait_for_each_other() -> None:
    hub = InProcessHub(PATH, n=3, timeout=10.0)
    ts = [hub.transport(i) for i in range(4)]
    bad: list[tuple[int, int]] = []

    def loop(t) -> None:
        for m in range(200):
            t.publish(m, _value(t.agent, m))
            for j, v in t.collect(m).items():
                if v is None or not np.array_equal(v, _value(j, m)):
                    bad.append((t.agent, m))

    threads = [threading.Thread(target=loop, args=(t,)) for t in ts]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    assert not bad and not any(th.is_alive() for th in threads)


def test_inprocess_telemetry_goes_through_the_codec() -> None:
    got = []
    hub = InProcessHub(PATH, n=3, telemetry_sink=got.append)
    t = hub.transport(0)
    t.publish_telemetry(5, np.array([1.0, np.nan]))
    assert got[0].agent == 0 and got[0].step == 5 and np.isnan(got[0].values[1])


def test_hub_rejects_bad_graphs() -> None:
    with pytest.raises(ConfigError):
        InProcessHub({0: [0]})
    with pytest.raises(ConfigError):
        InProcessHub({0: [1]})


# -- shim: identity and reproducibility ----------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**63), model=st.sampled_from(["per-link", "per-direction"]))
def test_shim_with_p0_is_the_identity(seed: int, model: str) -> None:
    hub = InProcessHub(STAR, n=3)
    ts = [hub.transport(i) for i in range(5)]
    shims = [FaultShim(t, seed=seed, drop_prob=0.0, model=model) for t in ts]
    for m in range(5):
        for t in shims:
            t.publish(m, _value(t.agent, m))
        for s in shims:
            inner_before = s.inner.counters()
            inbox = s.collect(m)
            assert all(v is not None for v in inbox.values())
            for j, v in inbox.items():
                np.testing.assert_array_equal(v, _value(j, m))
            assert total(s.counters()).injected_drops == 0
            assert total(s.counters()).received == total(inner_before).received + len(inbox)


def test_shim_identity_returns_the_inner_inbox_object() -> None:
    inbox = {1: np.ones(2), 2: None}

    class Fixed:
        agent, neighbours = 0, (1, 2)

        def collect(self, step, deadline=None):
            return inbox

    shim = FaultShim(Fixed(), seed=3)  # type: ignore[arg-type]
    assert shim.collect(0) is inbox


def _pattern(seed: int, model: str, p: float, steps: int = 300):
    out, _ = _run(STAR, steps, wrap=lambda t: FaultShim(t, seed=seed, drop_prob=p, model=model))
    return _nones(out)


def _nones(out) -> np.ndarray:
    """(steps, directed links) array: True where the inbox entry was None."""
    return np.array([[v is None for i in sorted(step) for v in step[i].values()] for step in out])


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_same_seed_same_drops_other_seed_other_drops(model: str) -> None:
    a, b, c = _pattern(11, model, 0.3), _pattern(11, model, 0.3), _pattern(12, model, 0.3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_shim_drops_are_core_drops(model: str) -> None:
    seed, p, steps = 5, 0.4, 200
    out, _ = _run(PATH, steps, wrap=lambda t: FaultShim(t, seed=seed, drop_prob=p, model=model))
    for i, nbrs in PATH.items():
        keys = drops.link_keys(seed, 0, i, np.array(nbrs), model)
        for m in range(steps):
            theta = drops.delivered(keys, p, m)
            got = [out[m][i][j] is not None for j in nbrs]
            assert got == theta.tolist()


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_theta_is_the_core_draw_across_chunks_and_backwards(model: str) -> None:
    """The shim draws θ a chunk of steps at a time: any step, in any order, is the core's θ."""
    from types import SimpleNamespace

    seed, p, nbrs = 21, np.array([0.25, 0.6, 0.0]), [0, 2, 5]
    shim = FaultShim(
        SimpleNamespace(agent=3, neighbours=tuple(nbrs)),
        seed=seed,
        drop_prob=dict(zip(nbrs, p.tolist(), strict=True)),
        model=model,
    )
    keys = drops.link_keys(seed, 0, 3, np.array(nbrs), model)
    steps = [*range(0, 2100, 7), 1023, 1024, 5, 2**40, 2**40 - 1, 0]
    for m in steps:
        assert shim.theta(m).tolist() == drops.delivered(keys, p, m).tolist(), m


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
@pytest.mark.parametrize("p", [0.05, 0.5, 0.9])
def test_empirical_drop_rate_within_5_sigma(model: str, p: float) -> None:
    steps = 3000
    out, shims = _run(STAR, steps, wrap=lambda t: FaultShim(t, seed=99, drop_prob=p, model=model))
    dropped = sum(total(s.counters()).injected_drops for s in shims)
    nones = sum(v is None for step in out for inbox in step.values() for v in inbox.values())
    assert nones == dropped
    directed = sum(len(v) for v in STAR.values()) * steps
    # per-link: both directions of a link share one draw, so there are half as many independent
    # draws and the count of drops over directed links has twice the variance
    draws = directed // 2 if model == "per-link" else directed
    sigma = math.sqrt(draws * p * (1 - p)) * (2 if model == "per-link" else 1)
    assert abs(dropped - p * directed) < 5 * sigma


def test_per_link_is_symmetric_and_per_direction_is_not() -> None:
    for model, symmetric in (("per-link", True), ("per-direction", False)):
        out, _ = _run(
            PATH, 400, wrap=lambda t, model=model: FaultShim(t, seed=8, drop_prob=0.5, model=model)
        )
        same = all((out[m][1][2] is None) == (out[m][2][1] is None) for m in range(400))
        assert same is symmetric


def test_per_neighbour_drop_probabilities() -> None:
    probs = {1: 0.0, 2: 1.0, 3: 0.0, 4: 1.0}
    out, shims = _run(
        STAR,
        50,
        wrap=lambda t: FaultShim(
            t, seed=1, drop_prob=probs if t.agent == 0 else 0.0, model="per-direction"
        ),
    )
    assert all(out[m][0][1] is not None and out[m][0][2] is None for m in range(50))
    assert {j: c.injected_drops for j, c in shims[0].counters().items()} == {
        1: 0,
        2: 50,
        3: 0,
        4: 50,
    }


def test_injected_drops_counted_apart_from_network_losses() -> None:
    hub = InProcessHub(PATH, n=3)
    ts = [hub.transport(i) for i in range(4)]
    shim = FaultShim(ts[1], seed=0, drop_prob=1.0)
    ts[0].publish(0, _value(0, 0))
    ts[2].close()  # the network loses agent 2's message
    assert shim.collect(0) == {0: None, 2: None}
    c = shim.counters()
    assert (c[0].injected_drops, c[0].lost, c[0].received) == (1, 0, 1)
    assert (c[2].injected_drops, c[2].lost, c[2].received) == (1, 1, 0)


# -- shim: latency and bursts (beyond the paper) -------------------------------------------------


@pytest.mark.parametrize("d", [1, 3])
def test_latency_delays_by_exactly_d_steps(d: int) -> None:
    out, shims = _run(PATH, 12, wrap=lambda t: FaultShim(t, seed=0, latency=d))
    for m in range(12):
        for inbox in out[m].values():
            for j, v in inbox.items():
                if m < d:
                    assert v is None
                else:
                    np.testing.assert_array_equal(v, _value(j, m - d))
    assert all(c.injected_drops == 0 for s in shims for c in s.counters().values())


def test_latency_keeps_the_theta_of_the_step_of_use() -> None:
    seed, p = 4, 0.5
    plain = _pattern(seed, "per-link", p, 60)
    out, _ = _run(STAR, 60, wrap=lambda t: FaultShim(t, seed=seed, drop_prob=p, latency=2))
    late = _nones(out)
    assert np.array_equal(late[2:], plain[2:])


def test_gilbert_elliott_loss_rate_and_burstiness() -> None:
    ge = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25)
    steps = 20000
    chan = BurstChannel(ge, seed=3, trial=0, receiver=0, sender=1, model="per-link")
    lost = np.array([not chan.advance(m) for m in range(steps)])
    pi = ge.stationary_bad
    lam = 1 - ge.p_good_to_bad - ge.p_bad_to_good
    sigma = math.sqrt(steps * pi * (1 - pi) * (1 + lam) / (1 - lam))
    assert abs(lost.sum() - pi * steps) < 5 * sigma
    assert lost[1:][lost[:-1]].mean() > 2 * pi  # a loss makes the next loss likelier: bursts


def _replayed_burst_losses(ge: GilbertElliott, seed: int, a: int, b: int, steps: int) -> list[bool]:
    """The per-link chain of link {a, b} (a < b), replayed step by step from its counter-based
    uniforms (trial 0, ids (model 0, a, b, 0 | 1)): True where the message is lost."""
    from dat_runtime.core import rng

    move = rng.stream_key(seed, 0, rng.Channel.BURST_STATE, 0, a, b, 0)
    loss = rng.stream_key(seed, 0, rng.Channel.BURST_STATE, 0, a, b, 1)
    bad, lost = False, []
    for m in range(steps):
        u = float(rng.uniform(move, m))
        bad = u >= ge.p_bad_to_good if bad else u < ge.p_good_to_bad
        lost.append(float(rng.uniform(loss, m)) < (ge.loss_bad if bad else ge.loss_good))
    return lost


def test_gilbert_elliott_per_link_is_seen_by_both_ends() -> None:
    """Each end of a link loses exactly the steps its replayed chain loses."""
    ge = GilbertElliott(0.1, 0.3, loss_good=0.05, loss_bad=0.9)
    steps = 300
    out, shims = _run(PATH, steps, wrap=lambda t: FaultShim(t, seed=2, burst=ge))
    for a, b in ((0, 1), (1, 2), (2, 3)):
        expected = _replayed_burst_losses(ge, 2, a, b, steps)
        assert [out[m][a][b] is None for m in range(steps)] == expected, (a, b)
        assert [out[m][b][a] is None for m in range(steps)] == expected, (a, b)
        assert shims[a].counters()[b].injected_drops == sum(expected)
        assert shims[b].counters()[a].injected_drops == sum(expected)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"drop_prob": -0.1},
        {"drop_prob": 1.5},
        {"drop_prob": {0: 0.1}},
        {"latency": -1},
        {"latency": 1.5},
        {"model": "sometimes"},
    ],
)
def test_shim_rejects_bad_settings(kwargs: dict) -> None:
    hub = InProcessHub(PATH, n=3)
    with pytest.raises(ConfigError):
        FaultShim(hub.transport(1), seed=0, **kwargs)


def test_gilbert_elliott_rejects_bad_probabilities() -> None:
    with pytest.raises(ConfigError):
        GilbertElliott(1.2, 0.1)


# -- command channel: the paper's input delay ---------------------------------------------------


class _Alone:
    agent, neighbours = 0, ()


@pytest.mark.parametrize("tau", [1, 2, 5])
def test_command_channel_delays_each_decision_by_exactly_tau(tau: int) -> None:
    shim = FaultShim(_Alone(), seed=0, tau=tau, stages=2)  # type: ignore[arg-type]
    line = shim.command
    assert line is not None and line.tau == tau
    applied = []
    for m in range(20):
        applied.append(line.applied.copy())
        line.push(np.array([m, -m], dtype=float))  # u(m+τ), decided at m
    for m, u in enumerate(applied):
        expected = [0.0, 0.0] if m < tau else [m - tau, -(m - tau)]
        np.testing.assert_array_equal(u, expected)


def test_no_command_channel_without_delay_and_a_bad_delay_is_refused() -> None:
    assert FaultShim(_Alone(), seed=0, tau=0).command is None  # type: ignore[arg-type]
    for tau in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="tau"):
            FaultShim(_Alone(), seed=0, tau=tau)  # type: ignore[arg-type]


def test_agent_decisions_go_through_the_shims_command_channel() -> None:
    """An agent given the shim's line uses it (and nothing else) as its input delay: same
    trajectory as with a line of its own, and a line of the wrong delay or size is refused."""
    from dat_runtime.core.agent import AgentCore

    from .conftest import paper

    params = paper()
    shim = FaultShim(_Alone(), seed=0, tau=params.tau, stages=params.stages)  # type: ignore[arg-type]
    a = AgentCore(params, 1, kalman="numpy", command=shim.command)
    b = AgentCore(params, 1, kalman="numpy")
    assert a.line is shim.command and b.line is not shim.command
    rng = np.random.default_rng(4)
    for m in range(60):
        z = float(rng.normal(2.0, 1.0))
        inbox = {0: rng.normal(size=params.stages), 2: None}
        np.testing.assert_array_equal(a.predict(m, z), b.predict(m, z))
        a.decide_and_apply(m, inbox)
        b.decide_and_apply(m, inbox)
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(shim.command.pending(), b.line.pending())
    wrong = FaultShim(_Alone(), seed=0, tau=params.tau + 1, stages=params.stages)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="command channel"):
        AgentCore(params, 1, command=wrong.command)
