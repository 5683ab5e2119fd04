"""The Transport interface an agent uses each step, and the per-link counters
(docs/design.md §3, §4).

An agent's step m, whatever carries the messages (in-process hub, Zenoh, a fault shim around
either)::

    transport.publish(m, x_hat)          # x̂_i^p(m+τ|m), p = 1..n
    inbox = transport.collect(m)         # {j: x̂_j(m+τ|m) or None} for every neighbour j
    transport.publish_telemetry(m, v)    # optional

``collect(m)`` without a deadline is **lockstep**: it returns once the step-m message of every
live neighbour was delivered or given up on.  With ``deadline`` (a ``time.monotonic()`` value) it
is **realtime**: whatever is not in by the deadline is lost.  ``None`` in the inbox means "not
received" for any reason; the counters say which:

- ``injected_drops``: the fault shim set θ_ij(m) = 0 (a pure function of the seed; counted
  whether or not the network had delivered the message);
- ``lost``: the network did not deliver the step-m message in time (neighbour gone, silent past
  the timeout, or past the realtime deadline);
- ``late``: a message arrived for a step that was already closed (it was counted as lost then),
  or a duplicate;
- ``invalid``: a payload failed validation (CodecError) and was discarded.

``received`` counts step-m messages the network delivered in time (before the shim's decision).

Faults a link lived through (kept by transports that can see them, zero otherwise):

- ``gone``: the neighbour's liveliness token disappeared (process ended or killed, link cut);
- ``back``: it reappeared after being gone (a restarted process, a healed link, a reconnection);
- ``recovered``: step messages that arrived not on the prediction key but as the answer to this
  agent asking the neighbour for its newest prediction (the message put during an outage was lost;
  they are included in ``received``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Inbox", "LinkCounters", "Transport", "total"]

Inbox = dict[int, NDArray[np.float64] | None]


@dataclass(slots=True)
class LinkCounters:
    """Counts for one directed link j → i, kept by the receiver i."""

    received: int = 0
    injected_drops: int = 0
    lost: int = 0
    late: int = 0
    invalid: int = 0
    gone: int = 0
    back: int = 0
    recovered: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for logs and telemetry)."""
        return {name: getattr(self, name) for name in _FIELDS}

    def copy(self) -> LinkCounters:
        """An independent copy (every field named: an agent copies its counters at each step)."""
        return LinkCounters(
            self.received,
            self.injected_drops,
            self.lost,
            self.late,
            self.invalid,
            self.gone,
            self.back,
            self.recovered,
        )


# field names, once: dataclasses.asdict deep-copies, which an agent's per-batch telemetry felt
_FIELDS = tuple(f.name for f in fields(LinkCounters))


def total(counters: Mapping[int, LinkCounters]) -> LinkCounters:
    """Sum of the counters over all links."""
    cs = list(counters.values())
    return LinkCounters(*[sum(getattr(c, name) for c in cs) for name in _FIELDS])


@runtime_checkable
class Transport(Protocol):
    """What an agent needs from the network, one call of each per step."""

    @property
    def agent(self) -> int:
        """This agent's id."""
        ...

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Neighbour ids, sorted; ``collect`` returns one entry for each."""
        ...

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Send this agent's step-``step`` prediction, shape (n,), to its neighbours."""
        ...

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Neighbours' step-``step`` predictions, ``None`` where not received.

        ``deadline=None``: lockstep.  Otherwise a ``time.monotonic()`` instant: realtime.
        """
        ...

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Send a telemetry vector for the monitor (may be a no-op)."""
        ...

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the per-neighbour counters."""
        ...

    def counters_view(self) -> Mapping[int, LinkCounters]:
        """The per-neighbour counters themselves, not a copy: the same objects for the
        transport's life, changed only by its own calls (``collect``).  Read them before the
        next such call and keep nothing; only a :class:`~dat_runtime.transport.shim.FaultShim`
        wrapping the transport adds to them (``injected_drops``)."""
        ...

    def close(self) -> None:
        """Release every resource; idempotent."""
        ...
