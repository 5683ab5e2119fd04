"""An agent's first step costs what any step does: ``prepare(start)`` of its sensor and its core,
and ``theta(start)`` of its fault shim, make the step tables' chunk from ``start`` on before the
clock starts (agent_process), and change no value the steps then give; a pool's
``PoolCore.prepare(start)`` does the same for its input table (pool)."""

from __future__ import annotations

import numpy as np
import pytest

from dat_runtime.core import rng
from dat_runtime.core.agent import AgentCore, Mode
from dat_runtime.runtime import pool_core
from dat_runtime.runtime.pool_core import PoolCore
from dat_runtime.runtime.sensor import SimulatedSensor
from dat_runtime.transport.inprocess import InProcessHub
from dat_runtime.transport.shim import FaultShim

from .conftest import paper


def _steps(params, start: int, prepared: bool, moves: list[int]) -> list[tuple]:
    """Steps start … start + 9 of agent 1's sensor, core and shim (the shim's draws, the core's
    predictions, the sensor's readings), ``moves`` counting the tables' chunks made in them."""
    agent, seed = 1, 4
    hub = InProcessHub({i: [j for j, _ in params.neighbours(i)] for i in range(4)}, n=params.stages)
    sensor = SimulatedSensor(params, agent, seed)
    for m in range(start):
        sensor.read(m)
        sensor.advance(m)
    core = AgentCore(params, agent, Mode.FULL, kalman="numpy")
    with FaultShim(
        hub.transport(agent),
        seed=seed,
        drop_prob=dict(params.neighbours(agent)),
        model=params.drop_model,
        tau=params.tau,
        stages=params.stages,
    ) as shim:
        if prepared:
            core.prepare(start)
            shim.theta(start)
            sensor.prepare(start)
        moves.clear()
        out = []
        for m in range(start, start + 10):
            z, r = sensor.read(m)
            x = core.predict(m, z).copy()
            out.append((z, r, x, shim.theta(m)))
            core.decide_and_apply(m, dict.fromkeys(shim.neighbours))
            sensor.advance(m)
        return out


@pytest.mark.parametrize("start", [0, 37, 5000])
def test_prepared_steps_make_no_chunk_and_give_the_same_values(monkeypatch, start: int) -> None:
    params = paper()
    moves: list[int] = []
    move = rng.StepTable._move

    def counted(self, step: int) -> None:
        moves.append(step)
        move(self, step)

    monkeypatch.setattr(rng.StepTable, "_move", counted)
    plain = _steps(params, start, prepared=False, moves=moves)
    assert moves  # unprepared, the first step makes the tables' chunks
    prepared = _steps(params, start, prepared=True, moves=moves)
    assert moves == []
    for a, b in zip(plain, prepared, strict=True):
        assert a[0] == b[0] and a[1] == b[1]
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[3], b[3])


def _pool_steps(params, start: int, prepared: bool, tables: list[int]) -> list[tuple]:
    """Steps start … start + 9 of a pool of agents 0 and 2 (its predictions and its state after
    each step, agents 1 and 3 remote and silent), ``tables`` counting the input tables made."""
    core = PoolCore(params, [0, 2], seed=4, start=start)
    remote = np.zeros((len(core.remote), params.stages))
    present = np.zeros(len(core.remote), dtype=bool)
    if prepared:
        core.prepare(start)
    tables.clear()
    out = []
    for m in range(start, start + 10):
        x_hat = core.predict(m).copy()
        core.decide_and_apply(m, remote, present)
        out.append((x_hat, core.x.copy(), core.r_used.copy()))
    return out


def test_a_prepared_pool_makes_no_input_table_in_its_first_steps(monkeypatch) -> None:
    # from step 0 (a rejoining pool's constructor runs the inputs up to its start, which makes
    # the table that covers it)
    params, start = paper(), 0
    tables: list[int] = []
    make = pool_core.input_table

    def counted(schedules, k0: int, k1: int):
        tables.append(k0)
        return make(schedules, k0, k1)

    monkeypatch.setattr(pool_core, "input_table", counted)
    plain = _pool_steps(params, start, prepared=False, tables=tables)
    assert tables  # unprepared, the first step makes the table
    prepared = _pool_steps(params, start, prepared=True, tables=tables)
    assert tables == []
    for a, b in zip(plain, prepared, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
