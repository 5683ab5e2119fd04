"""The monitor's bookkeeping: telemetry in, the results directory out (the same as ``simulate``).

:class:`TraceAssembler` holds every (step, agent) telemetry vector it is given, tells how far the
run has got, computes the live figures of the newest complete step — r̄(k), ‖r̄(k) 1 − x^n(k)‖ and
the bound δ(k) = (α/β)^n ‖r̃(k)‖ — and writes ``summary.json`` and ``trace.parquet`` as trial 0.
"""

from __future__ import annotations

import contextlib
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.format import open_memmap
from numpy.typing import NDArray

from dat_runtime import results
from dat_runtime.core import theory
from dat_runtime.core.params import Params
from dat_runtime.runtime import telemetry
from dat_runtime.transport.ids import span

__all__ = ["Live", "TraceAssembler"]


@dataclass(frozen=True)
class Live:
    step: int  # newest step with telemetry from every agent (−1: none yet)
    error: float  # ‖r̄(k) 1 − x^n(k)‖
    delta: float  # (α/β)^n ‖r̃(k)‖


ENDS_NAME = "ends.bin"  # the store's log of batch ends (_EndsLog)
_RECEIVED, _LOST = telemetry.COUNTERS.index("received"), telemetry.COUNTERS.index("lost")


_END = struct.Struct("<IqqI")  # agent, process start, batch end, count of int64 values after it


class _EndsLog:
    """Every batch end the assembler was given, as appended records (agent, process start, end,
    then its counters and link counters): in a file when the trace is file-backed, in memory
    otherwise.  It is read back only when an agent's process gets a new successor (a restart),
    so the counters kept in memory do not grow with the run."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._mem = bytearray()
        self._file = None if path is None else open(path, "w+b")

    def append(self, agent: int, start: int, end: int, values: NDArray[np.int64]) -> None:
        rec = _END.pack(agent, start, end, len(values)) + values.astype("<i8", copy=False).tobytes()
        if self._file is None:
            self._mem += rec
        else:
            self._file.write(rec)

    def ends(self, agent: int, start: int) -> Iterator[tuple[int, NDArray[np.int64]]]:
        """(end, values) of every batch of ``agent``'s process that started at ``start``."""
        if self._file is None:
            data: bytes | bytearray = self._mem
        else:
            self._file.flush()
            self._file.seek(0)
            data = self._file.read()
            self._file.seek(0, 2)
        at = 0
        while at < len(data):
            a, st, e, count = _END.unpack_from(data, at)
            at += _END.size
            if a == agent and st == start:
                yield e, np.frombuffer(data, dtype="<i8", count=count, offset=at).astype(np.int64)
            at += 8 * count

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class _Process:
    """One process of an agent: its newest batch end and the end chosen for its count, with
    their counters (the elementwise maximum of copies of a batch)."""

    __slots__ = ("chosen", "chosen_end", "newest", "newest_end", "target")

    def __init__(self, target: int | None, end: int, values: NDArray[np.int64]) -> None:
        self.target = target  # the next process's start (None: no later process)
        self.newest_end, self.newest = end, values
        self.chosen_end, self.chosen = end, values

    def better(self, end: int) -> bool:
        """Whether ``end`` is nearer the end this process is counted up to than the chosen one."""
        return _rank(end, self.target) < _rank(self.chosen_end, self.target)


def _rank(end: int, target: int | None) -> tuple[int, int]:
    """The order ends are chosen in: the newest when no later process, else the nearest to its
    start (the lower one on a tie)."""
    return (-end, 0) if target is None else (abs(end - target), end)


class _Totals:
    """One agent's counters summed over its processes, each step's messages counted once.

    Within one process the counters are cumulative and received + lost grows by exactly one per
    neighbour and step (every step collects once from every neighbour), so a batch of k steps
    from step s whose counters say received + lost = d·c was sent by a process that started at
    step s + k − c.  Batches are grouped by that start; copies of a batch are merged by their
    elementwise maximum.

    A restarted agent's process may report steps its predecessor had reported too (it rejoins at
    a step the old one had done).  A step counts for the newest process that had started by it:
    each process's counters are taken at the next process's start, from its batch that ends
    there (a restarted agent with a journal hands one over: :mod:`.agent_journal`), or, without
    one, from its batch ending nearest to it (the lower on a tie); a process that no later one
    overlaps counts up to its newest batch.  Exact in any arrival order, and a copy of a batch
    changes nothing.

    Only each process's chosen and newest batch ends are held in memory; every batch end also
    goes to the assembler's :class:`_EndsLog`, read back for a process whose next process is
    newly seen, so the memory does not grow with the run.
    """

    def __init__(self, degree: int, agent: int, log: _EndsLog) -> None:
        self.degree = degree
        self._agent, self._log = agent, log
        self._n_counts = len(telemetry.COUNTERS)
        self.processes: dict[int, _Process] = {}  # by start
        self._zero = np.zeros(self._n_counts + len(telemetry.LINK_COUNTERS) * degree, np.int64)

    def take(self, step: int, k: int, values: NDArray[np.int64]) -> None:
        """A batch of ``k`` steps from ``step`` with its counters ``values`` (int64: the
        :data:`telemetry.COUNTERS`, then the link counters row by row)."""
        start = step + k - (values[_RECEIVED] + values[_LOST]) // self.degree if self.degree else 0
        start, end = int(start), step + k
        self._log.append(self._agent, start, end, values)
        proc = self.processes.get(start)
        if proc is None:
            later = [s for s in self.processes if s > start]
            earlier = [s for s in self.processes if s < start]
            self.processes[start] = _Process(min(later) if later else None, end, values)
            if earlier:  # its predecessor is now counted up to this start
                self._rechoose(max(earlier), start)
            return
        if end == proc.newest_end:
            proc.newest = np.maximum(proc.newest, values)
        elif end > proc.newest_end:
            proc.newest_end, proc.newest = end, values
        if end == proc.chosen_end:
            proc.chosen = np.maximum(proc.chosen, values)
        elif proc.better(end):
            proc.chosen_end, proc.chosen = end, values

    def _rechoose(self, start: int, target: int) -> None:
        """The process that started at ``start`` is counted up to ``target`` now: choose again
        among all its batch ends."""
        proc = self.processes[start]
        proc.target = target
        best: dict[int, NDArray[np.int64]] = {}
        for e, v in self._log.ends(self._agent, start):
            best[e] = np.maximum(best[e], v) if e in best else v
        proc.chosen_end = min(best, key=lambda e: _rank(e, target))
        proc.chosen = best[proc.chosen_end]

    def _total(self) -> NDArray[np.int64]:
        return sum((p.chosen for p in self.processes.values()), self._zero)

    def counts(self) -> NDArray[np.int64]:
        return self._total()[: self._n_counts]

    def links(self) -> NDArray[np.int64]:
        return self._total()[self._n_counts :].reshape(self.degree, len(telemetry.LINK_COUNTERS))

    def runs(self) -> list[tuple[int, int]]:
        """The agent's processes seen, in order: (first step, steps reported by its newest batch).
        An agent without neighbours has no counters to tell its processes apart: one."""
        if not self.degree:
            return [(0, 0)] if self.processes else []
        return [
            (start, int(p.newest[[_RECEIVED, _LOST]].sum()) // self.degree)
            for start, p in sorted(self.processes.items())
        ]


class TraceAssembler:
    """Every (step, agent) record of one run (module docstring).

    ``store``: a directory for the trace's arrays.  Without it they are anonymous memory that
    grows with the run (doubling), about ``8·(n + 2) + 1`` bytes per (step, agent) recorded.
    With it they are file-backed (``numpy`` memmaps of the whole run's size, sparse until
    written): what has been recorded lives in the page cache, which the kernel writes back and
    may reclaim, and the process's anonymous memory does not grow with the steps.  The files are
    a scratch copy of what the journal holds; :meth:`discard` removes them.
    """

    def __init__(self, params: Params, steps: int, *, store: Path | None = None) -> None:
        self.params = params
        self.steps = steps
        self._store = store
        self._files: dict[str, NDArray[Any]] = {}
        # storage grows with the run (doubling), so a long run costs only what it has recorded
        self._alloc(min(steps, 1024))
        # each agent's counters summed over its processes (see _Totals)
        self._degrees = [len(params.neighbours(i)) for i in range(params.n_agents)]
        if store is not None:
            store.mkdir(parents=True, exist_ok=True)
        self._ends = _EndsLog(None if store is None else store / ENDS_NAME)
        self._totals = [_Totals(d, i, self._ends) for i, d in enumerate(self._degrees)]
        self.rejected = 0  # payloads that did not fit (wrong count, step or agent out of range)
        self.duplicates = 0
        self._complete_upto = -1
        # per agent, the newest run of consecutive steps held: [begin, end), kept as batches come
        # (the monitor asks for it several times a second; a scan would grow with the run)
        self._begin = np.zeros(params.n_agents, dtype=np.int64)
        self._end = np.zeros(params.n_agents, dtype=np.int64)
        self._held_count = 0  # (step, agent) records held
        self.theory = theory.analyse(params)
        self._ratio_n = self.theory.ratio**params.stages

    def _alloc(self, rows: int) -> None:
        n_agents, n = self.params.n_agents, self.params.stages
        old = getattr(self, "have", None)
        k = 0 if old is None else len(old)
        if self._store is not None:  # file-backed: views of the first rows, filled as they grow
            if not self._files:
                self._store.mkdir(parents=True, exist_ok=True)
                full = {"stages": (n,), "r": (), "r_hat": ()}
                for name, tail in full.items():
                    self._files[name] = open_memmap(
                        self._store / f"{name}.npy", "w+", np.float64, (self.steps, n_agents, *tail)
                    )
                self._files["have"] = open_memmap(
                    self._store / "have.npy", "w+", np.bool_, (self.steps, n_agents)
                )
            # plain ndarray views of the maps: indexing a memmap subclass costs several times more
            f = {name: arr.view(np.ndarray) for name, arr in self._files.items()}
            for name in ("stages", "r", "r_hat"):
                f[name][k:rows] = np.nan
            self.stages, self.r, self.r_hat = f["stages"][:rows], f["r"][:rows], f["r_hat"][:rows]
            self.have = f["have"][:rows]  # a new file's zeros: False
            return
        stages, r = np.full((rows, n_agents, n), np.nan), np.full((rows, n_agents), np.nan)
        r_hat, have = np.full((rows, n_agents), np.nan), np.zeros((rows, n_agents), dtype=bool)
        if old is not None:
            stages[:k], r[:k], r_hat[:k], have[:k] = self.stages, self.r, self.r_hat, old
        self.stages, self.r, self.r_hat, self.have = stages, r, r_hat, have

    def discard(self) -> None:
        """Remove the file-backed store's files (the results are written; the journal keeps the
        run).  The arrays stay readable; their disk space is freed once they are dropped."""
        if self._store is None:
            return
        for name in self._files:
            (self._store / f"{name}.npy").unlink(missing_ok=True)
        self._ends.close()
        (self._store / ENDS_NAME).unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            self._store.rmdir()

    def add(self, agent: int, step: int, values: NDArray[np.float64]) -> int:
        """Store one telemetry batch starting at ``step``; returns how many (step, agent) records
        were new to it, 0 (and counted as rejected) if it does not belong to this run.  A record
        already held is kept and counted as a duplicate."""
        if not 0 <= agent < self.params.n_agents:
            self.rejected += 1
            return 0
        n = self.params.stages
        try:
            rec, tail = telemetry.split(values, n, self._degrees[agent])
        except ValueError:
            self.rejected += 1
            return 0
        k = len(rec)
        stop = step + k
        if not (0 <= step and stop <= self.steps):
            self.rejected += 1
            return 0
        if stop > len(self.have):
            self._alloc(min(self.steps, max(2 * len(self.have), stop)))
        have = self.have[step:stop, agent]
        if not have.any():  # the usual case: a batch seen for the first time
            self.stages[step:stop, agent] = rec[:, :n]
            self.r[step:stop, agent] = rec[:, n]
            self.r_hat[step:stop, agent] = rec[:, n + 1]
            have[:] = True
            new = k
        else:
            fresh = ~have
            idx = np.arange(step, stop)[fresh]
            new = len(idx)
            self.duplicates += k - new
            self.stages[idx, agent] = rec[fresh, :n]
            self.r[idx, agent] = rec[fresh, n]
            self.r_hat[idx, agent] = rec[fresh, n + 1]
            self.have[idx, agent] = True
        self._held_count += new
        self._totals[agent].take(step, k, tail)
        self._track(agent, step, stop)
        return new

    def _track(self, i: int, first: int, stop: int) -> None:
        """Steps ``first`` … ``stop`` − 1 of agent i are held now: move its newest run."""
        begin, end = int(self._begin[i]), int(self._end[i])
        if stop > end:
            if first > end:  # past a hole: the newest run starts here
                begin = first
            end = stop
        if first < begin <= stop:  # it reaches the run from below: the run starts earlier
            begin = first
            have = self.have[:, i]
            while begin > 0:  # and earlier still if steps below were held already
                lo = max(0, begin - 4096)
                holes = np.flatnonzero(~have[lo:begin])
                if holes.size:
                    begin = lo + int(holes[-1]) + 1
                    break
                begin = lo
        self._begin[i], self._end[i] = begin, end

    @property
    def counters(self) -> NDArray[np.int64]:
        """Per agent, its counters (:data:`telemetry.COUNTERS`) summed over its processes."""
        return np.array([self._totals[i].counts() for i in range(self.params.n_agents)])

    @property
    def link_counters(self) -> dict[tuple[int, int], NDArray[np.int64]]:
        """Per directed link j → i: (delivered, injected_drops, lost) as agent i reported them,
        summed over its processes."""
        out = {}
        for i in range(self.params.n_agents):
            links = self._totals[i].links()
            for (j, _), row in zip(self.params.neighbours(i), links, strict=True):
                out[(i, j)] = row
        return out

    def held(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Per agent, the newest run of consecutive steps held: (begin, end), steps begin …
        end − 1 (0, 0: none).  begin is 0 when it is held from step 0 on; a restarted agent's
        run starts after the gap its first process left (or earlier, when there is none)."""
        return self._begin.copy(), self._end.copy()

    def complete_upto(self) -> int:
        """The newest step k such that every step ≤ k has telemetry from every agent."""
        k = self._complete_upto
        while k + 1 < len(self.have) and self.have[k + 1].all():
            k += 1
        self._complete_upto = k
        return k

    def done(self) -> bool:
        return self.complete_upto() == self.steps - 1

    def live(self) -> Live:
        k = self.complete_upto()
        if k < 0:
            return Live(-1, math.nan, math.nan)
        x_n, r = self.stages[k, :, -1], self.r[k]
        r_bar = r.mean()
        return Live(
            k,
            float(np.linalg.norm(r_bar - x_n)),
            float(self._ratio_n * np.linalg.norm(r - r_bar)),
        )

    def observed_faults(self) -> dict[str, Any]:
        """What the telemetry shows of the agents' processes: ``summary.json``'s ``faults`` when
        no launcher writes its own (a deployment whose engine restarts the agents).

        A new process of an agent is told from its counters (:class:`_Totals`): each process
        counts from zero, so its batches name the step it started at.  Per agent: its processes
        (first step, steps reported), ``restarts`` (processes after the first), ``rejoined_at``
        (the last one's first step, after a restart), ``finished`` (its last step is in) and
        ``steps_missing`` (steps of the run with no telemetry from it: the steps it was down, or
        lost).  A process killed before its first batch went out leaves no trace here.
        """
        last = self.steps - 1
        per_agent = []
        for i in range(self.params.n_agents):
            runs = self._totals[i].runs()
            held = int(self.have[:, i].sum())
            per_agent.append(
                {
                    "agent": i,
                    "processes": [{"first_step": s, "steps": k} for s, k in runs],
                    "restarts": max(0, len(runs) - 1),
                    "rejoined_at": runs[-1][0] if len(runs) > 1 else None,
                    "finished": bool(last < len(self.have) and self.have[last, i]),
                    "steps_missing": self.steps - held,
                }
            )
        return {
            "observed_by": "monitor",
            "agent_restarts": sum(a["restarts"] for a in per_agent),
            "per_agent": per_agent,
        }

    def missing(self) -> int:
        """(step, agent) records of the whole run not received (yet)."""
        return self.steps * self.params.n_agents - self._held_count

    def missing_ranges(self, most: int = 3, groups: int = 8) -> str:
        """Which steps are missing, per agent ("agent 2: 250-259, 300-309"; at most ``most``
        ranges each), for the closing message of an incomplete run.  Agents missing the same
        steps share one entry ("agents 0-249: 0-2999"), and past ``groups`` entries the rest are
        counted, so the line stays short at any N."""
        have = np.zeros((self.steps, self.params.n_agents), dtype=bool)
        have[: len(self.have)] = self.have[: self.steps]
        by_gaps: dict[str, list[int]] = {}
        for i in np.flatnonzero(~have.all(axis=0)).tolist():
            gone = np.flatnonzero(~have[:, i])
            cuts = np.flatnonzero(np.diff(gone) > 1)
            firsts = np.concatenate([[gone[0]], gone[cuts + 1]])
            lasts = np.concatenate([gone[cuts], [gone[-1]]])
            shown = [f"{a}-{b}" if b > a else f"{a}" for a, b in zip(firsts, lasts, strict=True)]
            more = f" and {len(shown) - most} more" if len(shown) > most else ""
            by_gaps.setdefault(f"{', '.join(shown[:most])}{more}", []).append(i)
        parts = [
            f"agent{'s' if len(ids) > 1 else ''} {span(ids)}: {gaps}"
            for gaps, ids in by_gaps.items()
        ]
        rest = sum(len(ids) for ids in list(by_gaps.values())[groups:])
        tail = [f"{rest} more agent{'s' if rest > 1 else ''} missing other steps"] if rest else []
        return "; ".join(parts[:groups] + tail)

    def write(
        self, out: Path, *, config: dict[str, Any], source: dict[str, Any], all_stages: bool = False
    ) -> results.Final:
        """Write the results directory.

        The trace holds every step up to the newest one any agent reported (an interrupted run
        stops there); a (step, agent) that never reported stays NaN.  The final figures are those
        of the newest step every agent reported.
        """
        reported = np.flatnonzero(self.have.any(axis=1))
        upto = int(reported[-1]) + 1 if reported.size else 0
        every = np.flatnonzero(self.have[:upto].all(axis=1))  # a restarted agent leaves a gap
        k = int(every[-1]) if every.size else 0
        x_star = theory.lemma4(self.params)[-1]  # once: a dense eigendecomposition for N ≤ 2,000
        final = results.final_figures(
            self.params, self.theory, self.stages[k : k + 1, :, -1], self.r[k : k + 1], k, x_star
        )
        counters = self.counters
        network = {c: counters[:, idx].tolist() for idx, c in enumerate(telemetry.COUNTERS)}
        links = [
            {
                "receiver": i,
                "sender": j,
                **dict(zip(telemetry.LINK_COUNTERS, v.tolist(), strict=True)),
            }
            for (i, j), v in sorted(self.link_counters.items())
        ]
        extra = {
            "steps_recorded": upto,
            "network": {
                "per_agent": network,
                "per_link": links,
                "missing_telemetry": int((~self.have[:upto]).sum()),
                "rejected_telemetry": self.rejected,
                "duplicate_telemetry": self.duplicates,
            },
            # a launcher replaces this with its own record of the processes it supervised
            "faults": self.observed_faults(),
        }
        st = self.stages[:upto]
        results.write(
            out,
            config=config,
            params=self.params,
            th=self.theory,
            final=final,
            source={**source, **extra},
            x=st[:, None, :, -1],
            r=self.r[:upto, None, :],
            r_hat=self.r_hat[:upto, None, :],
            stages=st[:, None] if all_stages else None,
            x_star=x_star,
        )
        return final

    def link_delivery(self) -> NDArray[np.float64]:
        """Observed delivery rate of each undirected link (edge order): predictions used over
        steps done, both directions."""
        reported = self.have.sum(axis=0)  # steps each agent (as a receiver) has reported
        out = np.empty(len(self.params.edges))
        link_counters = self.link_counters
        for e, (i, j) in enumerate(self.params.edges.tolist()):
            used = link_counters[(i, j)][0] + link_counters[(j, i)][0]
            out[e] = used / max(int(reported[i] + reported[j]), 1)
        return out
