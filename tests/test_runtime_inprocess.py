"""The agent loop over the in-process transport and the fault shim equals the simulator."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from dat_runtime.runtime import telemetry
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.sensor import SimulatedSensor
from dat_runtime.sim import simulate
from dat_runtime.transport.base import LinkCounters

from .conftest import paper
from .helpers import inprocess_run


@pytest.mark.parametrize(("model", "every"), [("per-link", 1), ("per-direction", 7)])
def test_agent_loop_over_shim_equals_simulator(model: str, every: int) -> None:
    params = paper(f"network.drop_model='{model}'")
    steps, seed = 150, 21
    asm, results = inprocess_run(params, steps, seed, telemetry_every=every)
    sim = simulate(params, trials=1, steps=steps, seed=seed, all_stages=True)
    assert asm.done() and asm.duplicates == 0 and asm.rejected == 0
    np.testing.assert_allclose(asm.stages, sim.stages[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(asm.r, sim.r[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(asm.r_hat, sim.r_hat[:, 0], atol=1e-9, rtol=0)
    # every agent did every step; the only losses are the shim's, at about p = 0.5
    for r in results:
        assert r.steps_done == steps and r.counters.lost == 0 and r.counters.invalid == 0
    injected = sum(r.counters.injected_drops for r in results)
    links = sum(len(params.neighbours(i)) for i in range(params.n_agents)) * steps
    assert abs(injected / links - 0.5) < 5 * np.sqrt(0.25 / links) * 2
    # the monitor's counters are the agents' own
    assert asm.counters[:, 1].sum() == injected
    # per directed link, every step's prediction was either used or dropped by the shim
    for (i, j), (used, dropped, lost) in asm.link_counters.items():
        assert used + dropped == steps and lost == 0, (i, j)
    np.testing.assert_allclose(asm.link_delivery(), 0.5, atol=0.15)


def test_assembler_rejects_what_does_not_fit_and_keeps_first_copies() -> None:
    params = paper("algorithm.stages=3")
    asm = TraceAssembler(params, 20)
    rec = [telemetry.record(np.full(3, float(m)), 1.0, 2.0) for m in range(5)]
    from dat_runtime.transport.base import LinkCounters

    good = telemetry.pack(rec, LinkCounters(received=5), [(3, 2, 0)])  # agent 0 has 1 neighbour
    assert asm.add(0, 0, good)
    assert not asm.add(0, 0, good[:-1])  # wrong length
    assert not asm.add(0, 18, good)  # runs past the last step
    assert not asm.add(7, 0, good)  # no such agent
    assert asm.add(0, 3, good)  # overlaps steps 3, 4: those are duplicates
    assert (asm.rejected, asm.duplicates) == (3, 2)
    assert asm.stages[4, 0, 0] == 4.0 and asm.stages[7, 0, 0] == 4.0
    assert asm.complete_upto() == -1 and asm.missing() == 20 * 4 - 8


@given(
    stages=st.integers(1, 5),
    batches=st.lists(st.integers(0, 6), min_size=1, max_size=4),
    kept=st.integers(0, 6),
)
def test_recorder_packs_what_pack_packs_batch_after_batch(
    stages: int, batches: list[int], kept: int
) -> None:
    """The agent's reused batch buffer gives the payloads of :func:`telemetry.pack`, and a batch
    cut short keeps its first records."""
    from dat_runtime.transport.base import LinkCounters

    capacity, step = 6, 0
    rec = telemetry.Recorder(stages, capacity)
    counters, links = LinkCounters(received=7, lost=1, late=2), [(5, 1, 1), (4, 2, 0)]
    for size in batches:
        rec.start(step)
        records = []
        for m in range(step, step + size):
            x, r, r_hat = np.arange(stages) + 0.5 * m, float(m), -float(m)
            rec.add(x, r, r_hat)
            records.append(telemetry.record(x, r, r_hat))
        assert rec.first == step and len(rec) == size
        if size:
            np.testing.assert_array_equal(
                rec.pack(counters, links), telemetry.pack(records, counters, links)
            )
        step += size
    rec.keep(kept)
    assert len(rec) == min(kept, batches[-1])
    if len(rec):
        np.testing.assert_array_equal(
            rec.pack(counters, links), telemetry.pack(records[:kept], counters, links)
        )
    with pytest.raises(IndexError):  # a full batch takes no more
        rec.start(0)
        for _ in range(capacity + 1):
            rec.add(np.zeros(stages), 0.0, 0.0)


@pytest.mark.parametrize("agent", [0, 3])
def test_simulated_sensor_equals_the_reference_model_bit_for_bit(agent: int) -> None:
    """The agent's scalar sensor draws and steps exactly as the simulator's ReferenceModel row."""
    from dat_runtime.core.network import agent_sensor
    from dat_runtime.core.reference import Schedule

    params = paper("reference.h=[1.0, 0.5, 2.0, 1.5]")
    sensor = SimulatedSensor(params, agent, seed=11)
    model = agent_sensor(params, agent, seed=11)
    schedule: Schedule = params.inputs[agent]
    for m in range(300):
        z, r = sensor.read(m)
        noise = model.noise(m)
        assert z == float(model.measure(m, noise)[0])
        assert r == float(model.r[0])
        sensor.advance(m)
        model.advance(m, schedule.values(np.array([m])), noise)


def _held_by_scan(have: np.ndarray) -> tuple[list[int], list[int]]:
    """The newest run of consecutive held steps per agent, from the whole table."""
    begin, end = [], []
    for col in have.T:
        idx = np.flatnonzero(col)
        e = int(idx[-1]) + 1 if idx.size else 0
        holes = np.flatnonzero(~col[:e])
        begin.append(int(holes[-1]) + 1 if holes.size else 0)
        end.append(e)
    return begin, end


_BLOCK = st.builds(
    lambda a, b, k: (a, 50 * b, 50 * k), st.integers(0, 3), st.integers(0, 199), st.integers(1, 6)
)
_ANY = st.tuples(st.integers(0, 3), st.integers(0, 9000), st.integers(1, 300))


@settings(max_examples=80, deadline=None)
@given(batches=st.lists(st.one_of(_BLOCK, _ANY), min_size=1, max_size=40))
@example(batches=[(1, 0, 100), (1, 200, 100), (1, 100, 100)])  # a fill joins two runs
@example(batches=[(2, 0, 300), (2, 9000, 50), (2, 4400, 300), (2, 300, 4100), (2, 4700, 300)])
def test_assembler_keeps_the_newest_held_run_as_a_scan_finds_it(batches) -> None:
    """What the acks name, kept as batches come (holes, fills from below, copies, a batch
    reaching over a hole and chunk edges of the backward search), equals a scan of the table."""
    from dat_runtime.transport.base import LinkCounters

    params = paper("algorithm.stages=1")
    steps = 10_000
    asm = TraceAssembler(params, steps)
    for agent, step, k in batches:
        k = min(k, steps - step)
        rec = [telemetry.record(np.zeros(1), 1.0, 2.0)] * k
        links = [(0, 0, 0)] * len(params.neighbours(agent))
        held = int(asm.have.sum())
        added = asm.add(agent, step, telemetry.pack(rec, LinkCounters(), links))
        assert added == int(asm.have.sum()) - held  # what add counts as new is what it now holds
        begin, end = asm.held()
        assert (begin.tolist(), end.tolist()) == _held_by_scan(asm.have)


def _counted_batch(step: int, received: int, lost: int, k: int = 10) -> np.ndarray:
    """Agent 0's telemetry batch of k steps from ``step`` (1 neighbour), with the cumulative
    counters of the process that sent it."""
    from dat_runtime.transport.base import LinkCounters

    rec = [telemetry.record(np.zeros(3), 1.0, 2.0) for _ in range(k)]
    counters = LinkCounters(received=received, lost=lost, injected_drops=received // 2)
    return telemetry.pack(rec, counters, [(received - received // 2, received // 2, lost)])


@pytest.mark.parametrize("order", ["in step order", "shuffled"])
def test_counters_add_up_over_an_agents_processes(order: str) -> None:
    """A restarted agent's counters start again at zero: the monitor's totals are the sum of each
    process's newest counters, whatever order the batches come in (a monitor that recovers
    batches from the caches gets them out of order)."""
    params = paper("algorithm.stages=3")
    asm = TraceAssembler(params, 100)
    first = [(0, 10, 0), (10, 20, 0), (20, 28, 2)]  # process 1: steps 0..29, then killed
    second = [(40, 10, 0), (50, 20, 0), (60, 25, 5)]  # process 2 rejoined at step 40
    batches = first + second
    if order == "shuffled":
        batches = [batches[i] for i in (4, 0, 5, 2, 1, 3)]
    for step, received, lost in batches:
        assert asm.add(0, step, _counted_batch(step, received, lost)) == 10
    asm.add(0, 60, _counted_batch(60, 25, 5))  # a copy (journal replay and cache): once
    got = dict(zip(telemetry.COUNTERS, asm.counters[0].tolist(), strict=True))
    assert (got["received"], got["lost"], got["injected_drops"]) == (28 + 25, 2 + 5, 14 + 12)
    delivered, dropped, lost = asm.link_counters[(0, 1)].tolist()
    assert (delivered, dropped, lost) == (14 + 13, 14 + 12, 7)
    # what an incomplete run's closing message names: agent 0's gap, the others' whole run
    assert asm.missing_ranges(most=2) == "agent 0: 30-39, 70-99; agents 1-3: 0-99"


def test_an_incomplete_runs_message_names_each_gap_once_for_the_agents_that_share_it() -> None:
    """The closing line of an incomplete run stays one short line at any N: agents missing the
    same steps are one entry, and past the entries shown the rest are counted."""
    params = paper(
        "graph={kind='ring', agents=40}",
        "algorithm.stages=3",
        "reference.initial={kind='uniform', low=0.0, high=1.0, seed=1}",
        "reference.input={kind='zero'}",
    )
    asm = TraceAssembler(params, 100)

    def batch(step: int) -> np.ndarray:  # 10 steps of an agent with 2 neighbours
        rec = [telemetry.record(np.zeros(3), 1.0, 2.0) for _ in range(10)]
        return telemetry.pack(rec, LinkCounters(received=2 * (step + 10)), [(step + 10, 0, 0)] * 2)

    for i in range(30):  # 0-19 whole, 20-29 without steps 50-59, 30-39 nothing, 35 steps 0-9
        for step in range(0, 100, 10):
            if i < 20 or step != 50:
                asm.add(i, step, batch(step))
    asm.add(35, 0, batch(0))
    assert asm.missing() == 10 * 10 + 9 * 100 + 90
    expect = ["agents 20-29: 50-59", "agents 30-34,36-39: 0-99", "agent 35: 10-99"]
    assert asm.missing_ranges() == "; ".join(expect)
    assert asm.missing_ranges(groups=2) == "; ".join(
        [*expect[:2], "1 more agent missing other steps"]
    )
    assert asm.missing_ranges(groups=1) == f"{expect[0]}; 10 more agents missing other steps"


def test_a_first_process_that_sent_one_batch_is_told_apart() -> None:
    """Each batch names the step its process started at (received + lost is one per neighbour and
    step): a killed process's single batch and its successor's first one, with equal counters,
    are two processes."""
    params = paper("algorithm.stages=3")
    asm = TraceAssembler(params, 100)
    asm.add(0, 0, _counted_batch(0, 10, 0))  # process 1: steps 0..9, then killed
    asm.add(0, 40, _counted_batch(40, 9, 1))  # process 2 rejoined at 40
    asm.add(0, 40, _counted_batch(40, 9, 1))  # a copy
    got = dict(zip(telemetry.COUNTERS, asm.counters[0].tolist(), strict=True))
    assert (got["received"], got["lost"]) == (19, 1)


def test_the_monitor_records_what_it_saw_of_a_restart_in_faults() -> None:
    """Without a launcher, ``faults`` is what the telemetry shows: agent 0's two processes (the
    second started at step 40, after a gap), agent 1 never heard from."""
    params = paper("algorithm.stages=3")
    steps = 70
    asm = TraceAssembler(params, steps)
    for step, received, lost in [(0, 10, 0), (10, 20, 0), (20, 28, 2), (40, 10, 0), (50, 20, 0),
                                 (60, 25, 5)]:  # fmt: skip
        asm.add(0, step, _counted_batch(step, received, lost))
    faults = asm.observed_faults()
    assert faults["observed_by"] == "monitor" and faults["agent_restarts"] == 1
    a0, a1 = faults["per_agent"][:2]
    assert a0 == {
        "agent": 0,
        "processes": [{"first_step": 0, "steps": 30}, {"first_step": 40, "steps": 30}],
        "restarts": 1,
        "rejoined_at": 40,
        "finished": True,
        "steps_missing": 10,
    }
    assert (a1["processes"], a1["restarts"], a1["rejoined_at"]) == ([], 0, None)
    assert (a1["finished"], a1["steps_missing"]) == (False, steps)
