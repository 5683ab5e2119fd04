"""An agent's own journal (dat_runtime.runtime.agent_journal) and the monitor's counting of a
restarted agent's overlapping processes, without a network."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from dat_runtime.errors import ConfigError
from dat_runtime.runtime import telemetry
from dat_runtime.runtime.agent_journal import (
    AgentJournal,
    Segment,
    agent_digest,
    agent_path,
    hand_over_batches,
    read_segments,
)
from dat_runtime.runtime.journal_file import read
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.transport import codec
from dat_runtime.transport.base import LinkCounters
from dat_runtime.transport.inprocess import InProcessHub
from dat_runtime.transport.shim import FaultShim

from .conftest import paper
from .helpers import inprocess_run


def _journal(tmp_path: Path, rejoin: bool, run: str = "dat") -> AgentJournal:
    return AgentJournal(tmp_path, run=run, agent=2, steps=100, seed=1, stages=3, rejoin=rejoin)


def test_a_restarted_process_finds_its_predecessors_steps(tmp_path: Path) -> None:
    """Each process's start marker opens a segment; a fresh start empties the file, a rejoin keeps
    it; a journal of another run's agent is refused; a torn last record is cut off."""
    one = np.arange(3 + 2 + 5 + 3 * 2, dtype=np.float64)
    with _journal(tmp_path, rejoin=False) as j:
        j.begin(0)
        for m in range(5):
            j.step(m, one + m)
    with _journal(tmp_path, rejoin=True) as j:
        assert [(s.first, sorted(s.steps)) for s in j.segments] == [(0, [0, 1, 2, 3, 4])]
        np.testing.assert_array_equal(j.segments[0].steps[3], one + 3)
        j.begin(4)
        j.step(4, one)
    path = agent_path(tmp_path, 2)
    with open(path, "ab") as f:
        f.write(b"\x07\x00\x00")  # a record torn by a crash mid-write
    with _journal(tmp_path, rejoin=True) as j:
        assert [(s.first, s.end) for s in j.segments] == [(0, 5), (4, 5)]
    with pytest.raises(ConfigError, match="another config"):
        _journal(tmp_path, rejoin=True, run="other")
    with _journal(tmp_path, rejoin=False) as j:
        assert j.segments == []


def test_a_step_writer_appends_what_step_appends(tmp_path: Path) -> None:
    """The record a writer fills in place is byte for byte the one :meth:`AgentJournal.step`
    encodes afresh, at every step (its header's step and its CRC follow each rewrite)."""
    rng = np.random.default_rng(3)
    values = rng.normal(size=(6, 3 + 2 + 5 + 3 * 2))
    values[:, 5:] = rng.integers(0, 1000, size=(6, 11))
    for k, writer in enumerate((False, True)):
        with AgentJournal(
            tmp_path / str(k), run="dat", agent=2, steps=100, seed=1, stages=3, rejoin=False
        ) as j:
            j.begin(0)
            record = j.writer(values.shape[1])
            for m, v in zip((0, 1, 2, 7, 2**40, 99), values, strict=True):
                if writer:
                    record.values[:] = v
                    record.write(m)
                else:
                    j.step(m, v)
    a, b = (agent_path(tmp_path / str(k), 2).read_bytes() for k in range(2))
    assert a == b
    assert len(read(agent_path(tmp_path / "1", 2), agent_digest("dat", 2, 100, 1, 3))) == 7


def test_counters_copy_every_field() -> None:
    c = LinkCounters(*range(1, 9))
    assert c.copy() == c and c.copy() is not c


def test_a_written_step_keeps_the_counters_it_was_written_with(tmp_path: Path) -> None:
    """The agent fills each step's record from the transport's live counters (no copy): what a
    step wrote is on its way to the file once :meth:`StepWriter.write` returns, so the counters
    changing afterwards (the next collect) change no record already written."""
    live = {1: LinkCounters(), 4: LinkCounters()}
    rec = telemetry.Recorder(3, 1)
    size = telemetry.record_size(3) + len(telemetry.COUNTERS) + len(telemetry.LINK_COUNTERS) * 2
    with _journal(tmp_path, rejoin=False) as j:
        j.begin(0)
        writer = j.writer(size)
        for m in range(4):
            rec.start(m)
            rec.add(np.full(3, float(m)), 1.0, 2.0)
            rec.last_into(writer.values, live, [m, 2 * m], (1, 4))
            writer.write(m)
            live[1].received += 1  # after the write: step m's record must not see these
            live[4].lost += 2
            live[4].injected_drops += 3
    (seg,) = read_segments(
        iter(read(agent_path(tmp_path, 2), agent_digest("dat", 2, 100, 1, 3))), 2
    )
    assert sorted(seg.steps) == [0, 1, 2, 3]
    for m, values in seg.steps.items():
        c1 = LinkCounters(received=m)
        c4 = LinkCounters(lost=2 * m, injected_drops=3 * m)
        expected = telemetry.pack(
            [telemetry.record(np.full(3, float(m)), 1.0, 2.0)],
            LinkCounters(received=m, lost=2 * m, injected_drops=3 * m),
            [(m, c1.injected_drops, c1.lost), (2 * m, c4.injected_drops, c4.lost)],
        )
        np.testing.assert_array_equal(values, expected)


def test_a_shims_counters_view_is_its_snapshot_and_the_same_objects_each_step() -> None:
    """The view the journal reads holds what :meth:`counters` copies, the shim's drops included,
    and is the inner transport's own counters throughout the run (kept nowhere else)."""
    params = paper("algorithm.stages=3")
    hub = InProcessHub({i: [j for j, _ in params.neighbours(i)] for i in range(params.n_agents)})
    shims = [FaultShim(hub.transport(i), seed=4, drop_prob=0.5) for i in range(params.n_agents)]
    first = [dict(s.counters_view()) for s in shims]
    for m in range(30):
        for i, s in enumerate(shims):
            s.publish(m, np.full(3, float(i)))
        for s in shims:
            s.collect(m)
    for s, before in zip(shims, first, strict=True):
        view = s.counters_view()
        assert all(view[j] is c for j, c in before.items())
        assert dict(view) == s.counters() == s.inner.counters()
        assert all(c.received + c.lost == 30 for c in view.values())
    assert sum(c.injected_drops for s in shims for c in s.counters_view().values()) > 0


def test_the_journal_holds_every_step_as_the_batches_carry_it(tmp_path: Path) -> None:
    """Every agent of a lockstep run with drops journals each step it completes; handed over as
    batches, the journal alone gives the monitor the same trace and the same counters as the
    telemetry the agents sent."""
    params = paper("algorithm.stages=3")
    steps, every = 40, 7
    asm, _ = inprocess_run(params, steps, seed=5, telemetry_every=every, journal_dir=tmp_path)
    again = TraceAssembler(params, steps)
    run_id = codec.run_id("dat")
    for i in range(params.n_agents):
        records = read(agent_path(tmp_path, i), agent_digest("dat", i, steps, 5, params.stages))
        segments = read_segments(iter(records), i)
        assert [(s.first, s.end, len(s.steps)) for s in segments] == [(0, steps, steps)]
        for first, values in hand_over_batches(segments, None, lambda m: True, 11, 3):
            payload = codec.encode(codec.Kind.TELEMETRY, run_id, i, first, 3, values)
            msg = codec.decode(
                payload, kind=codec.Kind.TELEMETRY, run=run_id, sender=i, step=0, window=steps, n=3
            )
            assert again.add(i, msg.step, msg.values) == len(range(first, min(first + 11, steps)))
    assert again.have.all()
    np.testing.assert_array_equal(again.stages, asm.stages)
    np.testing.assert_array_equal(again.r_hat, asm.r_hat)
    np.testing.assert_array_equal(again.counters, asm.counters)
    for link, row in asm.link_counters.items():
        np.testing.assert_array_equal(again.link_counters[link], row)
    assert asm.counters[:, telemetry.COUNTERS.index("injected_drops")].sum() > 0


def _segment(first: int, outcomes: list[tuple[bool, bool]]) -> Segment:
    """A process of agent 0 (one neighbour) from step ``first``: per step (received, dropped by the
    shim), its one-step payloads with cumulative counters, as its journal holds them."""
    seg = Segment(first)
    c = LinkCounters()
    delivered = 0  # received and not dropped: used by the algorithm
    for k, (received, dropped) in enumerate(outcomes):
        c.received += received
        c.lost += not received
        c.injected_drops += dropped
        delivered += received and not dropped
        rec = telemetry.record(np.full(3, float(first + k)), 1.0, 2.0)
        seg.steps[first + k] = telemetry.pack(
            [rec], c.copy(), [(delivered, c.injected_drops, c.lost)]
        )
    return seg


@pytest.mark.parametrize(
    ("killed_after", "rejoin", "sent_every"),
    [(57, 55, 50), (62, 55, 10), (55, 55, 10), (30, 55, 10)],
    ids=["unsent-tail-overlaps", "sent-batch-overlaps", "meets", "gap"],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("file_backed", [False, True], ids=["in-memory", "file-backed"])
def test_overlapping_processes_count_each_step_once(
    killed_after: int, rejoin: int, sent_every: int, seed: int, file_backed: bool, tmp_path: Path
) -> None:
    """Agent 0's first process completes steps 0 … killed_after − 1 and sent its full batches; the
    restarted one rejoins at ``rejoin`` and hands the rest over (hand_over_batches); both report
    the steps between.  Whatever order the payloads come in, the monitor's counters are those of
    the first process's steps before the rejoin plus the second's from it: each step's messages
    once."""
    rng = random.Random(seed)
    steps = 100

    def outcomes(k: int) -> list[tuple[bool, bool]]:
        return [(rng.random() < 0.7, rng.random() < 0.5) for _ in range(k)]

    a = _segment(0, outcomes(killed_after))
    b = _segment(rejoin, outcomes(steps - rejoin))
    sent_by_a = sent_every * (killed_after // sent_every)  # its full batches, sent
    payloads = hand_over_batches([a], None, lambda m: m < sent_by_a, sent_every, 3)
    payloads += hand_over_batches([a], rejoin, lambda m: m >= sent_by_a, 50, 3)  # the hand-over
    payloads += hand_over_batches([b], None, lambda m: True, 10, 3)  # what the second one sends
    rng.shuffle(payloads)
    store = tmp_path / "store" if file_backed else None
    asm = TraceAssembler(paper("algorithm.stages=3"), steps, store=store)
    for first, values in payloads:
        asm.add(0, first, values)
    # the cumulative counters (5 summed, 3 of the one link) of a's last step before the rejoin,
    # and of b's last step
    tail_a = a.steps[min(rejoin, killed_after) - 1][-8:].astype(np.int64)
    tail_b = b.steps[steps - 1][-8:].astype(np.int64)
    np.testing.assert_array_equal(asm.counters[0], tail_a[:5] + tail_b[:5])
    np.testing.assert_array_equal(asm.link_counters[(0, 1)], tail_a[5:] + tail_b[5:])
    # every step either process completed is in the trace, the first process's below the rejoin
    done = set(range(killed_after)) | set(range(rejoin, steps))
    assert set(np.flatnonzero(asm.have[:, 0]).tolist()) == done
    before = min(rejoin, killed_after)
    np.testing.assert_array_equal(asm.stages[:before, 0, 0], np.arange(before, dtype=float))


@pytest.mark.parametrize("seed", range(6))
def test_three_processes_in_any_order_count_each_step_once(seed: int, tmp_path: Path) -> None:
    """Agent 0 restarted twice (processes from steps 0, 40 and 70, each killed after the next
    had started): whichever process's batches come first, even the middle one's last, each is
    counted up to the next one's start."""
    rng = random.Random(seed)
    steps = 100

    def outcomes(k: int) -> list[tuple[bool, bool]]:
        return [(rng.random() < 0.7, rng.random() < 0.5) for _ in range(k)]

    a, b, c = _segment(0, outcomes(45)), _segment(40, outcomes(33)), _segment(70, outcomes(30))
    payloads = hand_over_batches([a], None, lambda m: m < 40, 10, 3)
    payloads += hand_over_batches([a], 40, lambda m: m >= 40, 50, 3)
    payloads += hand_over_batches([b], None, lambda m: m < 70, 10, 3)
    payloads += hand_over_batches([b], 70, lambda m: m >= 70, 50, 3)
    payloads += hand_over_batches([c], None, lambda m: True, 10, 3)
    rng.shuffle(payloads)
    asm = TraceAssembler(paper("algorithm.stages=3"), steps, store=tmp_path / "store")
    for first, values in payloads:
        asm.add(0, first, values)
    tails = [seg.steps[m][-8:].astype(np.int64) for seg, m in ((a, 39), (b, 69), (c, 99))]
    np.testing.assert_array_equal(asm.counters[0], sum(t[:5] for t in tails))
    np.testing.assert_array_equal(asm.link_counters[(0, 1)], sum(t[5:] for t in tails))
    assert [s for s, _ in asm._totals[0].runs()] == [0, 40, 70]


def test_hand_over_batches_split_at_each_successors_start() -> None:
    """Two earlier processes (the second rejoined at 40 while the first had done 45 steps) and a
    third starting at 65, the monitor holding steps below 30: the first's steps 30 … 39, the
    second's 40 … 64, in batches of at most 8 consecutive steps, each ending where its process's
    count ends."""
    a = _segment(0, [(True, False)] * 45)
    b = _segment(40, [(True, True)] * 30)
    got = hand_over_batches([a, b], 65, lambda m: m >= 30, 8, 3)
    size = telemetry.record_size(3)
    spans = [(first, (len(v) - 5 - 3) // size) for first, v in got]
    assert spans == [(30, 8), (38, 2), (40, 8), (48, 8), (56, 8), (64, 1)]
    # each batch carries the counters of its last step, in its process
    _, values = got[1]
    np.testing.assert_array_equal(values[-8:], a.steps[39][-8:])
    # everything held: the first process still ends a batch exactly at the second's start
    held = hand_over_batches([a, b], 65, lambda m: False, 8, 3)
    assert [(f, (len(v) - 8) // size) for f, v in held] == [(39, 1), (64, 1)]
