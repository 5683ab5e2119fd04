"""The agent loop over the in-process transport and the fault shim equals the simulator."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dat_runtime.core.agent import AgentCore
from dat_runtime.runtime import telemetry
from dat_runtime.runtime.agent import run_agent
from dat_runtime.runtime.clock import Lockstep
from dat_runtime.runtime.sensor import SimulatedSensor
from dat_runtime.sim import simulate
from dat_runtime.transport.inprocess import InProcessHub
from dat_runtime.transport.shim import FaultShim

from .conftest import paper


def _run_threads(params, steps: int, seed: int):
    got: dict[tuple[int, int], np.ndarray] = {}
    lock = threading.Lock()

    def sink(msg) -> None:
        with lock:
            got[(msg.step, msg.agent)] = np.array(msg.values)

    hub = InProcessHub(
        {i: [j for j, _ in params.neighbours(i)] for i in range(params.n_agents)},
        n=params.stages,
        timeout=30.0,
        telemetry_sink=sink,
    )
    transports = [hub.transport(i) for i in range(params.n_agents)]
    results = [None] * params.n_agents
    errors: list[BaseException] = []

    def agent(i: int) -> None:
        drop = {j: p for j, p in params.neighbours(i)}
        with FaultShim(transports[i], seed=seed, drop_prob=drop, model=params.drop_model) as t:
            try:
                results[i] = run_agent(
                    AgentCore(params, i), t, Lockstep(), SimulatedSensor(params, i, seed), steps
                )
            except BaseException as err:  # surfaced below
                errors.append(err)

    threads = [threading.Thread(target=agent, args=(i,)) for i in range(params.n_agents)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert all(not t.is_alive() for t in threads)
    return got, results


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_agent_loop_over_shim_equals_simulator(model: str) -> None:
    params = paper(f"network.drop_model='{model}'")
    steps, seed = 150, 21
    got, results = _run_threads(params, steps, seed)
    sim = simulate(params, trials=1, steps=steps, seed=seed, all_stages=True)
    for (m, i), values in got.items():
        tel = telemetry.unpack(values, params.stages)
        np.testing.assert_allclose(tel.x, sim.stages[m, 0, i], atol=1e-9, rtol=0)
        assert tel.r == pytest.approx(sim.r[m, 0, i], abs=1e-12)
        assert tel.r_hat == pytest.approx(sim.r_hat[m, 0, i], abs=1e-9)
    assert len(got) == steps * params.n_agents
    # every agent did every step; the only losses are the shim's, at about p = 0.5
    for r in results:
        assert r.steps_done == steps and r.counters.lost == 0 and r.counters.invalid == 0
    injected = sum(r.counters.injected_drops for r in results)
    links = sum(len(params.neighbours(i)) for i in range(params.n_agents)) * steps
    assert abs(injected / links - 0.5) < 5 * np.sqrt(0.25 / links) * (
        2 if model == "per-link" else 1
    )
