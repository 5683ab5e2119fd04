"""The per-agent core: delay line, predictor exactness (eq5-3, eq5-7), scripted inboxes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dat_runtime.core.agent import AgentCore
from dat_runtime.core.algorithm import predict_state
from dat_runtime.core.delay import DelayLine
from dat_runtime.core.params import Mode

from .conftest import paper


@given(tau=st.integers(1, 9), pushes=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=40))
def test_delay_line_applies_each_decision_exactly_tau_steps_later(
    tau: int, pushes: list[float]
) -> None:
    line = DelayLine(tau, ())
    ring = DelayLine(tau, (), keep_sum=False)  # the same delays, without the sums
    applied = []
    for u in pushes:
        applied.append(float(line.applied))
        assert float(ring.applied) == applied[-1]
        # the look-ahead sum is the sum of the pending decisions after the applied one
        assert float(line.ahead_sum) == pytest.approx(float(line.pending()[1:].sum()), abs=1e-9)
        line.push(np.float64(u))
        ring.push(np.float64(u))
    assert applied == [0.0] * min(tau, len(pushes)) + pushes[: max(len(pushes) - tau, 0)]
    np.testing.assert_array_equal(ring.pending(), line.pending())
    with pytest.raises(AttributeError, match="keeps no sum"):
        ring.ahead_sum  # noqa: B018


def _scripted_run(params, steps, inbox_for):
    """Drive agent 0 alone; ``inbox_for(m)`` scripts what its neighbours sent."""
    agent = AgentCore(params, 0)
    published, true_x = [], []
    for m in range(steps):
        true_x.append(agent.x.copy())
        published.append(agent.predict(m, z=1.0).copy())
        agent.decide_and_apply(m, inbox_for(m))
    return np.array(published), np.array(true_x)


def test_prediction_error_follows_eq5_3_and_becomes_exact() -> None:
    """x̂(m+τ|m) = x(m+τ) − e(m+1) with e(m+1) = (1 − k_x)^{m+1} (x(0) − x̂(0|−1))  (eq5-3, eq5-7)."""
    params = paper("init.x=3.0", "init.x_hat=-1.0")
    tau, k_x = params.tau, params.k_x
    rng = np.random.default_rng(0)
    script = {
        m: {1: rng.normal(size=params.stages) if rng.random() < 0.5 else None} for m in range(120)
    }
    published, true_x = _scripted_run(params, 120, script.__getitem__)
    e0 = 3.0 - (-1.0)
    for m in range(120 - tau):
        expected_err = (1 - k_x) ** (m + 1) * e0
        np.testing.assert_allclose(true_x[m + tau] - published[m], expected_err, atol=1e-12)
    # once the observer error has decayed the prediction is the true future state
    np.testing.assert_allclose(published[80 : 120 - tau], true_x[80 + tau :], atol=1e-12)


def test_decision_uses_only_delivered_neighbours() -> None:
    """eq4-1 by hand for one step with τ = 0: a dropped neighbour (None) contributes nothing."""
    params = paper(
        "algorithm.tau=0",
        "algorithm.stages=3",
        "init.x=[[1,2,3],[0,0,0],[0,0,0],[0,0,0]]",
        "init.r_hat=0.5",
    )
    agent = AgentCore(params, 1)  # agent 1 has neighbours 0 and 2
    agent.x[:] = [1.0, 2.0, 4.0]
    agent.predict(0, z=0.0)
    x0 = np.array([0.0, 1.0, 1.0])
    agent.decide_and_apply(0, {0: x0, 2: None})
    eps, alpha = params.eps, params.alpha
    own = np.array([1.0, 2.0, 4.0])
    prev = np.array([0.5, 1.0, 2.0])  # x̂^0 = r̂(0), then the stages above
    u = -eps * (own - x0) + alpha * (prev - own)
    np.testing.assert_allclose(agent.x, own + u, atol=1e-15)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n=st.integers(3, 9),
    kind=st.sampled_from(["path", "ring", "star", "complete", "erdos-renyi"]),
)
def test_average_of_a_stage_is_kept_without_the_alpha_term(seed: int, n: int, kind: str) -> None:
    """With α = 0, τ = 0 and per-link drops, Σ_i x_i^p is invariant on any connected graph."""
    from dat_runtime.core import graph
    from dat_runtime.core.network import run_network

    assume(kind != "erdos-renyi" or graph.is_connected(graph.erdos_renyi(n, 0.6, seed), n))
    extra = f", prob=0.6, seed={seed}" if kind == "erdos-renyi" else ""
    params = paper(
        f"graph={{kind='{kind}', agents={n}{extra}}}",
        "algorithm.tau=0",
        "algorithm.alpha=0.0",
        "algorithm.epsilon=0.05",
        "network.drop_prob=0.3",
        "network.drop_model='per-link'",
        "reference.input={kind='zero'}",
        "reference.initial=0.0",
        f"init.x={np.linspace(-2, 3, n).tolist()}",
        allow_inadmissible=True,  # α = 0 is outside (0, 1 − ε d̄_max) on purpose
    )
    trace = run_network(params, 30, seed=seed, all_stages=True)
    sums = trace.stages.sum(axis=1)  # (T, n)
    np.testing.assert_allclose(sums, np.broadcast_to(sums[0], sums.shape), atol=1e-12)


def test_modes_publish_what_they_decide_from() -> None:
    params = paper()
    for mode in Mode:
        agent = AgentCore(params, 0, mode)
        out = agent.predict(0, z=2.0)
        if mode.uses_predictor:  # x̂(τ|0) = x̂(1|0): nothing decided yet, eq4-2 with u(0) = 0
            x0, x_hat0 = params.x0[0], params.x_hat0[0]
            expected = predict_state(x_hat0, x0, np.zeros_like(x0), params.k_x)
            np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12)
        else:
            np.testing.assert_allclose(out, agent.x)
        assert agent.r_est == (0.0 if mode.uses_kalman else 2.0)


@settings(max_examples=50, deadline=None)
@given(
    k0=st.integers(0, 20_000),
    length=st.integers(0, 40),
    chunk=st.integers(1, 64),
)
def test_schedule_cache_equals_the_schedule(k0: int, length: int, chunk: int) -> None:
    """The agent's chunked v(k) is the schedule's own, value for value (bit-equal), across chunk
    boundaries and moving back."""
    from dat_runtime.core.reference import Exponential, Schedule, ScheduleCache, Window

    schedule = Schedule((Exponential(0.04, 0.98), Window(0.25, 3, 7)))
    cache = ScheduleCache(schedule, chunk=chunk)
    for start in (k0, k0 + 1, max(0, k0 - 3)):  # moving on, then back
        window = [cache.value(k) for k in range(start, start + length)]
        assert window == schedule.values(np.arange(start, start + length)).tolist()
        assert cache.value(start) == float(schedule.values(np.array([start]))[0])


@settings(max_examples=50, deadline=None)
@given(
    k0=st.integers(0, 20_000),
    tau=st.integers(0, 9),
    chunk=st.integers(1, 64),
)
def test_predictor_inputs_are_the_schedules_values_and_window_sum(
    k0: int, tau: int, chunk: int
) -> None:
    """Each step's (v(m−1), v(m), Σ_{l=1}^{τ−1} v(m+l)) equals the schedule's values and the
    Python sum of its window, bit for bit, across chunk boundaries and moving back."""
    from dat_runtime.core.reference import Exponential, PredictorInputs, Schedule, Window

    schedule = Schedule((Exponential(0.04, 0.98), Window(0.25, 3, 7)))
    table = PredictorInputs(schedule, tau, chunk=chunk)

    def v(k: int) -> float:
        return float(schedule.values(np.array([k]))[0]) if k >= 0 else 0.0

    for m in [k0, k0 + 1, k0 + chunk, max(0, k0 - 3), 0, 1]:  # on, across a chunk, then back
        assert table[m] == (v(m - 1), v(m), sum(v(m + lag) for lag in range(1, tau)))


def test_link_counters_copy_total_and_dict() -> None:
    from dat_runtime.transport.base import LinkCounters, total

    a = LinkCounters(1, 2, 3, 4, 5, 6, 7, 8)
    b = a.copy()
    b.lost += 10
    assert a.lost == 3 and b.lost == 13
    assert total({0: a, 1: b}) == LinkCounters(2, 4, 16, 8, 10, 12, 14, 16)
    assert total({}) == LinkCounters()
    assert a.as_dict() == {
        "received": 1,
        "injected_drops": 2,
        "lost": 3,
        "late": 4,
        "invalid": 5,
        "gone": 6,
        "back": 7,
        "recovered": 8,
    }
