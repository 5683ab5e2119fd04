"""The monitor's side of the wire: telemetry in, and what it sends back to the agents.

- :func:`take_payload`, :class:`Intake`: one telemetry payload (from the journal) or sample (from
  the network) into the :class:`~dat_runtime.runtime.monitor.TraceAssembler`;
  :func:`take_agent_journals`: after the run, what the agents' own journals hold and it lacks;
- :class:`Acks`: the receipts, per agent the steps the journal holds (the agents wait for them
  before they exit);
- :class:`Refill`: asking an agent's telemetry cache again for a hole in its steps.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from dat_runtime.errors import CodecError, ConfigError
from dat_runtime.runtime.agent_journal import (
    agent_digest,
    agent_path,
    hand_over_batches,
    read_segments,
)
from dat_runtime.runtime.journal import RECOVERED, Journal, Record
from dat_runtime.runtime.journal import read as read_journal
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.protocol import say
from dat_runtime.transport import codec, keys

__all__ = [
    "ACK_EVERY_S",
    "Acks",
    "Intake",
    "Refill",
    "Tally",
    "take_agent_journals",
    "take_payload",
]

_STEP_AT = 24  # the header's u64 step, then u32 count, u32 reserved, then the values
_STEP = struct.Struct("<Q")
_ACK_TAIL = struct.Struct("<IId")  # count (1), reserved (0), the value b

ACK_EVERY_S = 0.2
"""The monitor's receipts go out at most this often (each is an fsync of the journal and a put per
agent); the agents need them only when they finish, and the last ones are sent at once."""


@dataclass
class Tally:
    """Where the monitor's records came from (``summary.json``'s ``recovery``)."""

    starts: int = 0  # monitor starts on this journal, this one included
    from_journal: int = 0  # (step, agent) records replayed from the journal
    recovered: int = 0  # records published before the monitor that took them in had started
    from_agent_journals: int = 0  # (step, agent) records read from the agents' journals


def take_payload(asm: TraceAssembler, payload: bytes, agent: int, run_id: int, steps: int) -> int:
    """Decode one telemetry payload that came on agent ``agent``'s key and add it; returns the
    number of new (step, agent) records (0 if invalid: counted as rejected)."""
    try:
        msg = codec.decode(
            payload,
            kind=codec.Kind.TELEMETRY,
            run=run_id,
            sender=agent,
            step=steps // 2,
            window=steps // 2 + 1,  # the batch's first step is in [0, T)
            n=asm.params.stages,
        )
    except CodecError:
        asm.rejected += 1
        return 0
    return asm.add(msg.agent, msg.step, msg.values)


def take_agent_journals(
    asm: TraceAssembler, directory: Path, run: str, seed: int, every: int
) -> list[Record]:
    """After the run: take in what the agents' journals in ``directory`` hold and the assembler
    lacks (the steps a killed agent completed and never sent, when nothing restarted it), as the
    telemetry batches a restarted agent would hand over (:mod:`.agent_journal`); returns their
    records for the monitor's journal.  An agent without a readable journal of this run is
    skipped."""
    params, steps, run_id = asm.params, asm.steps, codec.run_id(run)
    out = []
    for i in range(params.n_agents):
        path = agent_path(directory, i)
        if asm.have[:, i].sum() == steps or not path.exists():
            continue
        try:
            records = read_journal(path, agent_digest(run, i, steps, seed, params.stages))
        except (ConfigError, OSError) as err:
            say(f"monitor: agent {i}'s journal not read: {err}")
            continue
        have = asm.have[:, i]
        batches = hand_over_batches(
            read_segments(iter(records), i),
            None,
            lambda m: m >= len(have) or not have[m],  # noqa: B023 (used at once)
            every,
            params.stages,
        )
        for first, values in batches:
            payload = codec.encode(codec.Kind.TELEMETRY, run_id, i, first, params.stages, values)
            if take_payload(asm, payload, i, run_id, steps):
                out.append(Record(i, 0, payload))
    return out


class Intake:
    """Takes one run's telemetry samples into an assembler, for the monitor that subscribed to
    them (:meth:`take`).  Each agent's telemetry key is mapped to its id once, here: a sample on
    any other key is parsed (:func:`keys.agent_of`), and rejected if it is not an agent key of
    the run.

    ``started``: this monitor's start (``time.time()``); a sample stamped before it comes from an
    agent's cache, and its new records are counted in ``tally.recovered``."""

    def __init__(self, asm: TraceAssembler, run: str, started: float, tally: Tally) -> None:
        self._asm, self._run, self._run_id = asm, run, codec.run_id(run)
        self._steps, self._started, self._tally = asm.steps, started, tally
        self._agent_of = {keys.telemetry(run, i): i for i in range(asm.params.n_agents)}

    def take(self, sample: zenoh.Sample) -> Record | None:
        """Take one telemetry sample; returns its journal record if it brought anything new."""
        key = str(sample.key_expr)
        agent = self._agent_of.get(key)
        if agent is None:
            try:
                agent = keys.agent_of(key, self._run)
            except (CodecError, ConfigError):
                self._asm.rejected += 1
                return None
        payload = sample.payload.to_bytes()
        fresh = take_payload(self._asm, payload, agent, self._run_id, self._steps)
        if not fresh:
            return None
        stamp = sample.timestamp
        flags = 0
        if stamp is not None and stamp.get_time().timestamp() < self._started:
            flags = RECOVERED
            self._tally.recovered += fresh
        return Record(agent, flags, payload)


class Acks:
    """The monitor's receipts: per agent, the newest run of its consecutive steps in the journal
    (begin, end; begin 0 when held from step 0 on, later for a restarted agent whose predecessor
    left a gap), sent when it changes and every second anyway (a receipt sent just as an agent
    subscribes can be lost)."""

    def __init__(
        self, session: zenoh.Session, journal: Journal, asm: TraceAssembler, run: str, run_id: int
    ) -> None:
        self._session, self._journal, self._asm = session, journal, asm
        self._run, self._run_id = run, run_id
        self._sent = np.zeros((asm.params.n_agents, 2), dtype=np.int64)
        # agent -> its ack key and the first 24 bytes of its ack payload (magic … run id)
        self._heads: dict[int, tuple[str, bytes]] = {}
        self._last, self._last_all = 0.0, 0.0

    def _head(self, i: int) -> tuple[str, bytes]:
        """Agent i's ack key and the fixed part of its ack header (every field before the step,
        docs/wire-format.md), from the codec's own encoding."""
        n = self._asm.params.stages
        head = codec.encode(codec.Kind.ACK, self._run_id, i, 0, n, [0.0])[:_STEP_AT]
        self._heads[i] = (keys.ack(self._run, i), head)
        return self._heads[i]

    def send(self, now: float, *, force: bool = False) -> None:
        if not force and now - self._last < ACK_EVERY_S:
            return
        self._last = now
        begin, held = self._asm.held()
        every = force or now - self._last_all > 1.0
        if every:
            self._last_all = now
        todo = held > 0
        if not every:
            todo &= (begin != self._sent[:, 0]) | (held != self._sent[:, 1])
        agents = np.flatnonzero(todo).tolist()
        if not agents:
            return
        self._journal.sync()  # a receipt only for what is on disk
        block = zenoh.CongestionControl.BLOCK
        for i, b, h in zip(agents, begin[agents].tolist(), held[agents].tolist(), strict=True):
            key, head = self._heads.get(i) or self._head(i)
            payload = head + _STEP.pack(h) + _ACK_TAIL.pack(1, 0, b)
            self._session.put(key, payload, congestion_control=block)
        self._sent[agents, 0] = begin[agents]
        self._sent[agents, 1] = held[agents]


class Refill:
    """Asks an agent's telemetry cache again for steps the monitor still misses below the newest
    it holds from that agent (a hole, not a missing tail: heartbeats recover a tail).

    zenoh-ext's advanced subscriber asks the caches when it is declared, then recovers only
    samples after the first one it delivered from each source.  When an agent's live batch
    arrives just as that history query ends, the subscriber can deliver from the live batch on
    and drop the history replies it did get (zenoh 1.10.2), so a resumed monitor would miss the
    agent's steps from the end of its journal to that batch for good.  So a hole that is still
    there after ``after_s`` is asked for with a plain ``get`` on the agent's cache
    (:func:`keys.telemetry_cache`); the replies go where the subscriber's samples go
    (``deliver``).  At most ``tries`` times per agent and hole, ``every_s`` apart: a hole the
    cache no longer holds (a bounded cache, a restarted agent's gap) stays."""

    def __init__(
        self,
        session: zenoh.Session,
        asm: TraceAssembler,
        run: str,
        deliver: Callable[[zenoh.Sample], None],
        *,
        after_s: float = 1.0,
        every_s: float = 2.0,
        tries: int = 3,
        timeout_s: float = 10.0,
    ) -> None:
        self._session, self._asm, self._run, self._deliver = session, asm, run, deliver
        self._after, self._every, self._tries, self._timeout = after_s, every_s, tries, timeout_s
        self._seen: dict[int, tuple[int, float]] = {}  # agent -> (its newest run's begin, since)
        self._asked: dict[tuple[int, int], tuple[int, float]] = {}  # (agent, begin) -> (n, when)
        self._next = 0.0
        self.queries = 0  # gets sent

    def asked(self, agent: int) -> int:
        """How often agent ``agent``'s cache was asked, over all its holes."""
        return sum(n for (i, _), (n, _) in self._asked.items() if i == agent)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:  # a Zenoh thread: only queue it
            self._deliver(reply.ok)

    def check(self, now: float) -> None:
        if now < self._next:
            return
        self._next = now + 0.25
        begin, _ = self._asm.held()
        for i in [i for i in self._seen if begin[i] == 0]:  # held from step 0 on now
            del self._seen[i]
        for i, b in zip(np.flatnonzero(begin).tolist(), begin[begin != 0].tolist(), strict=True):
            seen, since = self._seen.setdefault(i, (b, now))
            if seen != b:
                self._seen[i] = (b, now)
                continue
            n, when = self._asked.get((i, b), (0, -math.inf))
            if now - since < self._after or n >= self._tries or now - when < self._every:
                continue
            self._asked[(i, b)] = (n + 1, now)
            self.queries += 1
            gone = int((~self._asm.have[:b, i]).sum())
            say(
                f"monitor: agent {i}: {gone} steps missing before step {b}, which it holds; "
                f"asking its telemetry cache again ({n + 1} of {self._tries})"
            )
            self._session.get(
                keys.telemetry_cache(self._run, i),
                self._on_reply,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY,
                timeout=self._timeout,
            )
