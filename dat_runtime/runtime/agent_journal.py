"""An agent's telemetry journal: every step it completes, on disk before it is batched.

An agent batches its telemetry (``runtime.telemetry_every`` steps per payload), so the steps of a
batch not yet sent would die with a SIGKILLed process.  With ``runtime.journal_dir`` set, the agent
appends each step it completes to ``agent-<i>.journal`` there (:mod:`.journal_file` framing: a
TELEMETRY payload of that one step, K = 1, with the counters up to it) right after the step's
decision, before its next prediction goes out.  A record handed to the kernel with ``write(2)``
survives the process however it ends: the page cache is the kernel's.  It does not survive the
host (power loss) unless fsynced, which the agent does not do per step (docs/runtime.md, "An
agent's journal").

A restarted agent (``--rejoin``) reopens the file and hands over, before its first step, what its
predecessors completed and the monitor lacks (:func:`hand_over_batches`), as ordinary telemetry
batches on its own key (docs/wire-format.md): the monitor takes them in as any other.
After the run, a monitor that can read the agents' journals (``run``: they are in its results
directory) takes in the same way what it still lacks of any agent.
"""

from __future__ import annotations

import hashlib
import json
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dat_runtime.runtime import telemetry
from dat_runtime.runtime.journal_file import START, Frame, Journal, Record
from dat_runtime.transport import codec

__all__ = [
    "AgentJournal",
    "Segment",
    "StepWriter",
    "agent_digest",
    "agent_path",
    "hand_over_batches",
    "read_segments",
]

_STEP = struct.Struct("<Q")
_STEP_AT = 24  # where a payload's header holds its step (docs/wire-format.md)


def agent_path(directory: Path, agent: int) -> Path:
    """Agent ``agent``'s journal in ``directory``."""
    return Path(directory) / f"agent-{agent}.journal"


def agent_digest(run: str, agent: int, steps: int, seed: int, stages: int) -> bytes:
    """SHA-256 naming one agent of one run, the header of its journal: a restarted agent never
    hands over the records of another run's agent."""
    text = json.dumps(["agent", run, agent, steps, seed, stages])
    return hashlib.sha256(text.encode()).digest()


@dataclass
class Segment:
    """What one process of an agent journaled: its first step and, per step it completed, the
    values of that step's one-step telemetry payload."""

    first: int
    steps: dict[int, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def end(self) -> int:
        """One past the newest step completed (``first`` when none)."""
        return max(self.steps) + 1 if self.steps else self.first


def read_segments(records: Iterator[Record], agent: int) -> list[Segment]:
    """The processes' segments in the order they started (records of another agent id, or that
    do not decode, are skipped)."""
    segments: list[Segment] = []
    for rec in records:
        if rec.agent == START and len(rec.payload) == _STEP.size:
            segments.append(Segment(_STEP.unpack(rec.payload)[0]))
        elif rec.agent == agent and segments and len(rec.payload) >= codec.HEADER_SIZE:
            step = int.from_bytes(rec.payload[_STEP_AT : _STEP_AT + _STEP.size], "little")
            values = np.frombuffer(rec.payload, dtype="<f8", offset=codec.HEADER_SIZE)
            segments[-1].steps[step] = values
    return segments


def hand_over_batches(
    segments: list[Segment],
    start: int | None,
    lacks: Callable[[int], bool],
    every: int,
    stages: int,
) -> list[tuple[int, NDArray[np.float64]]]:
    """The telemetry batches (first step, values) that hand the journaled steps over to the
    monitor: a predecessor's, for a process starting at step ``start``, or (``start`` None)
    every process's, after the run.  ``lacks(m)``: the monitor lacks step m (as far as known).

    Each process's steps count up to the next process's start (the later process reports its
    own steps from there on): the steps it lacks below that start are handed over, in batches
    of at most ``every`` consecutive steps.  When a predecessor completed steps at
    or past its successor's start, one batch of it also ends exactly there, so that the monitor
    has its counters at that step and counts each step's messages once
    (:class:`~dat_runtime.runtime.monitor._Totals`); that batch may repeat a step it holds.
    """
    size = telemetry.record_size(stages)
    out: list[tuple[int, NDArray[np.float64]]] = []
    for k, seg in enumerate(segments):
        stop = segments[k + 1].first if k + 1 < len(segments) else start
        if stop is None:
            stop = seg.end
        todo = sorted(m for m in seg.steps if m < stop and lacks(m))
        overlap = seg.end > stop and stop - 1 in seg.steps
        if overlap and (not todo or todo[-1] != stop - 1):
            todo.append(stop - 1)
        run: list[int] = []
        for m in todo:
            if run and (m != run[-1] + 1 or len(run) == every):
                out.append(_batch(seg, run, size))
                run = []
            run.append(m)
        if run:
            out.append(_batch(seg, run, size))
    return out


def _batch(seg: Segment, steps: list[int], size: int) -> tuple[int, NDArray[np.float64]]:
    """One payload's values: the records of ``steps`` (consecutive), then the counters of the
    last, which are cumulative."""
    last = seg.steps[steps[-1]]
    records = [seg.steps[m][:size] for m in steps]
    return steps[0], np.concatenate([*records, last[size:]])


class AgentJournal:
    """Agent ``agent``'s journal in ``directory`` for one run, opened by one of its processes:
    afresh by the first (``rejoin=False``), reopened by a restarted one, which then finds its
    predecessors' :attr:`segments`.

    :meth:`begin` marks the process's first step; :meth:`step` appends one completed step.
    """

    def __init__(
        self,
        directory: Path,
        *,
        run: str,
        agent: int,
        steps: int,
        seed: int,
        stages: int,
        rejoin: bool,
    ) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.path = agent_path(directory, agent)
        self._journal = Journal(
            self.path, agent_digest(run, agent, steps, seed, stages), resume=rejoin
        )
        self.segments = read_segments(self._journal.records(), agent)
        self._run_id, self._agent, self._n = codec.run_id(run), agent, stages

    def begin(self, first: int) -> None:
        """This process's steps start at ``first``."""
        self._journal.append([Record(START, 0, _STEP.pack(first))])

    def step(self, m: int, values: NDArray[np.float64]) -> None:
        """Append step ``m``: ``values`` as a one-step telemetry payload's (:func:`telemetry.pack`
        of its record, with the counters up to step m)."""
        payload = codec.encode(codec.Kind.TELEMETRY, self._run_id, self._agent, m, self._n, values)
        self._journal.append_one(self._agent, 0, payload)

    def writer(self, count: int) -> StepWriter:
        """A writer of this agent's steps whose one-step payloads hold ``count`` values: its
        :attr:`~StepWriter.values` are filled in place and :meth:`~StepWriter.write` appends them
        (what :meth:`step` does, without a new payload each step)."""
        return StepWriter(self._journal, self._run_id, self._agent, self._n, count)

    def close(self) -> None:
        self._journal.close()

    def __enter__(self) -> AgentJournal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class StepWriter:
    """One agent's one-step telemetry payload of ``count`` values, encoded once as
    :func:`codec.encode` does and rewritten in place at every step: fill :attr:`values`, then
    :meth:`write` step m's record (the payload with its header's step set to m)."""

    def __init__(self, journal: Journal, run_id: int, agent: int, stages: int, count: int) -> None:
        header = codec.encode(codec.Kind.TELEMETRY, run_id, agent, 0, stages, np.zeros(count))
        self._journal = journal
        self._frame = Frame(agent, 0, len(header))
        self._frame.payload[:] = header
        self._step = self._frame.payload[_STEP_AT : _STEP_AT + _STEP.size]
        self.values = np.frombuffer(self._frame.payload, dtype="<f8", offset=codec.HEADER_SIZE)

    def write(self, m: int) -> None:
        """Append step ``m`` with the values held now."""
        _STEP.pack_into(self._step, 0, m)
        self._journal.append_frame(self._frame)
