"""The monitor's telemetry intake (:class:`~dat_runtime.runtime.monitor_wire.Intake`): each
sample goes to its agent's steps of its own run, foreign keys are rejected, and what was stamped
before the monitor's start is counted as recovered."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dat_runtime.runtime import telemetry
from dat_runtime.runtime.journal import RECOVERED
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.monitor_wire import Intake, Tally
from dat_runtime.transport import LinkCounters, codec, keys

from .conftest import paper


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Time:
    def __init__(self, t: float) -> None:
        self._t = t

    def timestamp(self) -> float:
        return self._t


class _Stamp:
    def __init__(self, t: float) -> None:
        self._t = t

    def get_time(self) -> _Time:
        return _Time(self._t)


@dataclass
class _Sample:
    """What the intake reads of a ``zenoh.Sample``."""

    key_expr: str
    payload: _Payload
    timestamp: _Stamp | None = None


def _batch(run: str, agent: int, first: int, k: int, n: int, degree: int, value: float) -> bytes:
    records = [telemetry.record(np.full(n, value), 1.0, 2.0) for _ in range(k)]
    values = telemetry.pack(
        records, LinkCounters(received=degree * (first + k)), [(0, 0, 0)] * degree
    )
    return codec.encode(codec.Kind.TELEMETRY, codec.run_id(run), agent, first, n, values)


def test_two_intakes_in_one_process_each_take_only_their_runs_agents() -> None:
    params = paper()
    n, steps, k = params.stages, 20, 5
    degree = [len(params.neighbours(i)) for i in range(params.n_agents)]
    asm_a, asm_b = TraceAssembler(params, steps), TraceAssembler(params, steps)
    tally_a, tally_b = Tally(), Tally()
    a, b = Intake(asm_a, "run-a", 100.0, tally_a), Intake(asm_b, "run-b", 100.0, tally_b)

    def sample(run: str, key_agent: int, agent: int, first: int, value: float) -> _Sample:
        payload = _batch(run, agent, first, k, n, degree[agent], value)
        return _Sample(keys.telemetry(run, key_agent), _Payload(payload))

    for i in range(params.n_agents):
        rec = a.take(sample("run-a", i, i, 0, 10.0 + i))
        assert rec is not None and (rec.agent, rec.flags) == (i, 0)
    assert b.take(sample("run-b", 1, 1, 5, -1.0)) is not None
    assert a.take(sample("run-a", 0, 0, 0, 10.0)) is None  # a duplicate brings nothing
    assert asm_a.duplicates == k

    # rejected, each counted once: another run's key, a non-canonical id, an agent the run does
    # not have, a payload sent by another agent than its key's
    foreign = [
        sample("run-b", 0, 0, 5, 0.0),
        _Sample(
            "dat/run-a/agent/01/telemetry", _Payload(_batch("run-a", 1, 5, k, n, degree[1], 0))
        ),
        _Sample(keys.telemetry("run-a", params.n_agents), _Payload(b"")),
        sample("run-a", 2, 3, 5, 0.0),
    ]
    for s in foreign:
        assert a.take(s) is None
    assert asm_a.rejected == len(foreign)
    np.testing.assert_array_equal(asm_a.stages[:k, :, 0], np.tile(10.0 + np.arange(4), (k, 1)))
    assert not asm_a.have[k:].any()

    # run b saw only its own sample; a key of agent 1 of run b is agent 1 there
    assert asm_b.rejected == 0 and asm_b.have.sum() == k
    assert asm_b.have[5:10, 1].all() and (asm_b.stages[5:10, 1] == -1.0).all()

    # stamped before the monitor's start: recovered from an agent's cache
    old = sample("run-a", 3, 3, 10, 7.0)
    old.timestamp = _Stamp(99.0)
    rec = a.take(old)
    assert rec is not None and rec.flags == RECOVERED and tally_a.recovered == k
    new = sample("run-a", 2, 2, 10, 7.0)
    new.timestamp = _Stamp(101.0)
    rec = a.take(new)
    assert rec is not None and rec.flags == 0 and tally_a.recovered == k
    assert tally_b.recovered == 0
