"""Telemetry: what an agent reports to the monitor (codec kind TELEMETRY).

An agent sends one telemetry payload per batch of K consecutive steps (``runtime.telemetry_every``,
by default 50 in lockstep and about 0.2 s of steps in realtime; the last batch of a run may be
shorter).  The header's step is the batch's first step s; for a run
with n stages the values are::

    K records, one per step s, s+1, …, s+K−1, each of n + 2 values:
        x_i^1(m) … x_i^n(m)   the plant's stage states before u(m) is applied
        r_i(m)                the true reference (NaN for an external sensor)
        r̂_i(m)                the reference estimate used at step m (r̂_i(m), or z/h)
    then 5 values: received, injected_drops, lost, late, invalid — the link counters summed over
        i's neighbours, cumulative up to step s+K−1
    then, for each neighbour j of i in increasing id order, 3 values: delivered (predictions of j
        the algorithm used), injected_drops and lost on the link j → i, cumulative likewise

so ``count = K (n + 2) + 5 + 3 d_i`` for an agent with d_i neighbours.  The monitor rejects a
payload whose count does not have this form.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dat_runtime.transport.base import LinkCounters

__all__ = [
    "COUNTERS",
    "LINK_COUNTERS",
    "record_size",
    "record",
    "pack",
    "Recorder",
    "Batch",
    "split",
    "unpack",
]

COUNTERS = ("received", "injected_drops", "lost", "late", "invalid")
LINK_COUNTERS = ("delivered", "injected_drops", "lost")


def record_size(stages: int) -> int:
    return stages + 2


def record(x: NDArray[np.float64], r: float, r_hat: float) -> NDArray[np.float64]:
    """One step's record: x(m), r(m), r̂(m)."""
    out = np.empty(len(x) + 2)
    out[:-2] = x
    out[-2] = r
    out[-1] = r_hat
    return out


def pack(
    records: list[NDArray[np.float64]],
    counters: LinkCounters,
    links: list[tuple[int, int, int]] = (),
) -> NDArray[np.float64]:
    """A payload: the records, the summed counters, then (delivered, injected, lost) per neighbour
    in increasing neighbour id order."""
    return np.concatenate([*records, *_tail(counters, links)])


def _tail(counters: LinkCounters, links: list[tuple[int, int, int]]) -> list[ArrayLike]:
    return [
        [float(getattr(counters, c)) for c in COUNTERS],
        np.asarray(links, dtype=np.float64).ravel(),
    ]


class Recorder:
    """The batch an agent is filling: one record per step in a buffer made once (one numpy call
    per step instead of a new array), packed like :func:`pack` when the batch is sent."""

    def __init__(self, stages: int, capacity: int) -> None:
        self._rows = np.empty((capacity, record_size(stages)))
        self._x = self._rows[:, :stages]
        self._refs: list[tuple[float, float]] = []  # (r, r̂) of each record
        self.first = 0  # the step of the first record

    def __len__(self) -> int:
        return len(self._refs)

    def add(self, x: NDArray[np.float64], r: float, r_hat: float) -> None:
        """Append the record of step ``first + len(self)``; raises IndexError when full."""
        self._x[len(self._refs)] = x
        self._refs.append((r, r_hat))

    def pack(
        self, counters: LinkCounters, links: list[tuple[int, int, int]] = ()
    ) -> NDArray[np.float64]:
        """The payload of the records held (a new array: the buffer is reused)."""
        rows = self._rows[: len(self._refs)]
        rows[:, -2:] = self._refs
        return np.concatenate([rows.ravel(), *_tail(counters, links)])

    def last_into(
        self,
        out: NDArray[np.float64],
        counters: Mapping[int, LinkCounters],
        delivered: Sequence[int],
        order: Sequence[int],
    ) -> None:
        """Write into ``out`` the payload of the newest record alone (a batch of one step), as
        :meth:`pack` gives it for these counters summed over the links, then (delivered,
        injected_drops, lost) per neighbour of ``order`` (``delivered`` in the same order).
        Written out for the journal, which calls it at every step."""
        k = len(self._refs) - 1
        n = self._x.shape[1]
        received = injected = lost = late = invalid = 0
        tail = [*self._refs[k], 0, 0, 0, 0, 0]
        for j, used in zip(order, delivered, strict=True):
            c = counters[j]
            received += c.received
            injected += c.injected_drops
            lost += c.lost
            late += c.late
            invalid += c.invalid
            tail += (used, c.injected_drops, c.lost)
        tail[2:7] = received, injected, lost, late, invalid
        out[:n] = self._x[k]
        out[n:] = tail

    def start(self, first: int) -> None:
        """Empty the batch; its next record is step ``first``'s."""
        self._refs.clear()
        self.first = first

    def keep(self, count: int) -> None:
        """Drop all but the first ``count`` records."""
        del self._refs[max(count, 0) :]


@dataclass(frozen=True)
class Batch:
    x: NDArray[np.float64]  # (K, n)
    r: NDArray[np.float64]  # (K,)
    r_hat: NDArray[np.float64]  # (K,)
    counters: dict[str, int]
    links: NDArray[np.int64]  # (d, 3): delivered, injected_drops, lost per neighbour


def split(
    values: NDArray[np.float64], stages: int, degree: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A telemetry payload of an agent with ``degree`` neighbours: the (K, n + 2) records (a view
    of ``values``) and its counters as int64, the :data:`COUNTERS` then the ``degree`` rows of
    :data:`LINK_COUNTERS`; raises ValueError as :func:`unpack` does."""
    size = record_size(stages)
    extra = len(COUNTERS) + len(LINK_COUNTERS) * degree
    body = len(values) - extra
    if body < size or body % size:
        raise ValueError(f"telemetry has {len(values)} values, not K·{size} + {extra}")
    tail = values[body:]
    # min: a NaN or a negative value fails it; sum: an infinite one
    if tail.size and not (tail.min() >= 0 and tail.sum() < np.inf):
        raise ValueError("telemetry counters must be finite and non-negative")
    return values[:body].reshape(-1, size), tail.astype(np.int64)


def unpack(values: NDArray[np.float64], stages: int, degree: int = 0) -> Batch:
    """Split a telemetry payload of an agent with ``degree`` neighbours; raises ValueError if its
    length does not fit."""
    rec, tail = split(np.asarray(values), stages, degree)
    counts = tail[: len(COUNTERS)]
    links = tail[len(COUNTERS) :].reshape(degree, len(LINK_COUNTERS))
    return Batch(
        x=rec[:, :stages].copy(),
        r=rec[:, stages].copy(),
        r_hat=rec[:, stages + 1].copy(),
        counters={c: int(v) for c, v in zip(COUNTERS, counts, strict=True)},
        links=links,
    )
