"""The monitor's trace in file-backed arrays (``TraceAssembler(store=…)``): the same records and
results as the in-memory trace, and anonymous memory that does not grow with the trace."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from dat_runtime.runtime import telemetry
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.sim import simulate
from dat_runtime.transport.base import LinkCounters

from .conftest import paper


def _batches(params, sim, every: int) -> list[tuple[int, int, np.ndarray]]:
    """(agent, first step, payload values) of every telemetry batch of a drop-free run whose
    trace is ``sim``'s (trial 0), with the counters such a run reports."""
    steps = sim.r.shape[0]
    out = []
    for i in range(params.n_agents):
        d = len(params.neighbours(i))
        for first in range(0, steps, every):
            stop = min(first + every, steps)
            rec = [
                telemetry.record(sim.stages[m, 0, i], sim.r[m, 0, i], sim.r_hat[m, 0, i])
                for m in range(first, stop)
            ]
            links = [(stop, 0, 0)] * d
            out.append((i, first, telemetry.pack(rec, LinkCounters(received=d * stop), links)))
    return out


def _mapped(a: np.ndarray) -> bool:
    """Whether ``a`` is a view of a file mapping."""
    while a is not None and not isinstance(a, np.memmap):
        a = a.base if isinstance(a.base, np.ndarray) else None
    return a is not None


def test_file_backed_trace_holds_and_writes_what_the_in_memory_one_does(tmp_path: Path) -> None:
    params = paper("network.drop_prob=0.0")
    steps, every = 1500, 7  # past the first allocation (1024 rows): the store grows once
    sim = simulate(params, trials=1, steps=steps, seed=4, all_stages=True)
    batches = _batches(params, sim, every)
    order = np.random.default_rng(3).permutation(len(batches))
    mem = TraceAssembler(params, steps)
    disk = TraceAssembler(params, steps, store=tmp_path / "store")
    for asm in (mem, disk):
        for b in order:
            i, first, values = batches[b]
            assert asm.add(i, first, values) == len(range(first, min(first + every, steps)))
        i, first, values = batches[order[0]]
        assert asm.add(i, first, values) == 0  # a copy: duplicates only
        assert asm.done() and asm.duplicates == len(range(first, min(first + every, steps)))
    assert _mapped(disk.stages) and _mapped(disk.have) and not _mapped(mem.stages)
    for name in ("stages", "r", "r_hat", "have"):
        np.testing.assert_array_equal(getattr(disk, name), getattr(mem, name), err_msg=name)
    np.testing.assert_array_equal(disk.stages, sim.stages[:, 0])
    np.testing.assert_array_equal(disk.r_hat, sim.r_hat[:, 0])
    np.testing.assert_array_equal(disk.counters, mem.counters)
    assert (disk.complete_upto(), disk.missing()) == (steps - 1, 0)
    for name, asm in (("mem", mem), ("disk", disk)):
        (tmp_path / name).mkdir()
        asm.write(tmp_path / name, config={}, source={"source": "test"}, all_stages=True)
    assert json.loads((tmp_path / "disk/summary.json").read_text()) == json.loads(
        (tmp_path / "mem/summary.json").read_text()
    )
    assert pq.read_table(tmp_path / "disk/trace.parquet").equals(
        pq.read_table(tmp_path / "mem/trace.parquet")
    )
    disk.discard()
    assert not (tmp_path / "store").exists()
    np.testing.assert_array_equal(disk.r, mem.r)  # still readable until dropped


def _growth(asm: TraceAssembler, batches, quarter: int) -> tuple[int, int]:
    """Bytes Python and numpy allocated (tracemalloc) while the first quarter, then the other
    three quarters of ``batches`` went in."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        for i, first, values in batches[:quarter]:
            asm.add(i, first, values)
        mid = tracemalloc.get_traced_memory()[0]
        for i, first, values in batches[quarter:]:
            asm.add(i, first, values)
        end = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return mid - base, end - mid


def test_file_backed_trace_adds_no_anonymous_memory_per_step(tmp_path: Path) -> None:
    """Over 3/4 of a long run the in-memory trace allocates about its 8·(n + 2) + 1 bytes per
    (step, agent); the file-backed one allocates nothing that grows with the steps: the trace and
    every batch's counters go to its files (a few hundred bytes of numpy temporaries at most)."""
    params = paper("network.drop_prob=0.0")
    steps, every = 8000, 50
    sim = simulate(params, trials=1, steps=steps, seed=4, all_stages=True)
    batches = sorted(_batches(params, sim, every), key=lambda b: (b[1], b[0]))  # by step
    quarter = len(batches) // 4
    records = 3 * steps // 4 * params.n_agents
    per_record = 8 * (params.stages + 2) + 1
    mem = TraceAssembler(params, steps)
    _, mem_growth = _growth(mem, batches, quarter)
    disk = TraceAssembler(params, steps, store=tmp_path / "store")
    _, disk_growth = _growth(disk, batches, quarter)
    assert mem_growth >= 0.9 * records * per_record
    assert disk_growth < 4096, f"{disk_growth} bytes over {records} records"
    np.testing.assert_array_equal(disk.stages, mem.stages)
