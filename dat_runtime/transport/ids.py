"""Agent id sets of pooled processes: ``--ids`` lists and the slices ``run --agents-per-process``
makes (docs/scaling.md).

Pure functions of integers: no Zenoh, no numpy.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Iterable

from dat_runtime.errors import ConfigError

__all__ = ["parse_ids", "pool_ids", "process_slices", "slices", "span"]


def span(ids: Iterable[int]) -> str:
    """Ids as ranges, e.g. ``0-3,7`` (``none`` for no id)."""
    ordered = sorted(set(ids))
    parts: list[str] = []
    k = 0
    while k < len(ordered):
        e = k
        while e + 1 < len(ordered) and ordered[e + 1] == ordered[e] + 1:
            e += 1
        parts.append(str(ordered[k]) if e == k else f"{ordered[k]}-{ordered[e]}")
        k = e + 1
    return ",".join(parts) or "none"


def parse_ids(text: str) -> tuple[int, ...]:
    """``0-249``, ``0,4,7-9``: the agent ids, sorted; ConfigError for a malformed or repeated id."""
    ids: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.strip().isdigit() or (sep and not hi.strip().isdigit()):
            raise ConfigError(f"--ids {text!r}: expected ids and ranges like 0,4,7-9")
        first = int(lo)
        last = int(hi) if sep else first
        if last < first:
            raise ConfigError(f"--ids {text!r}: {part.strip()!r} is a range a-b with a > b")
        ids.extend(range(first, last + 1))
    if len(set(ids)) != len(ids):
        seen: set[int] = set()
        twice = {i for i in ids if i in seen or seen.add(i)}
        raise ConfigError(f"--ids {text!r}: agents {span(twice)} are listed more than once")
    return tuple(sorted(ids))


def pool_ids(text: str, n_agents: int, hostname: str | None = None) -> tuple[int, ...]:
    """The agents of ``--ids TEXT`` in a graph of ``n_agents``: a list (:func:`parse_ids`), or
    ``hostname:K``, the slice of the StatefulSet ordinal p of the host name (``agents-3`` is 3):
    agents p·K … min(p·K + K, N) − 1.  ConfigError for ids outside the graph or an empty slice."""
    match = re.fullmatch(r"hostname:(\d+)", text.strip())
    if match:
        size = int(match.group(1))
        if size < 1:
            raise ConfigError(f"--ids {text!r}: the slice size K must be >= 1")
        host = hostname if hostname is not None else socket.gethostname()
        ordinal = re.search(r"-(\d+)$", host)
        if ordinal is None:
            raise ConfigError(f"--ids {text!r}: host name {host!r} has no ordinal (NAME-<p>)")
        first = int(ordinal.group(1)) * size
        ids = tuple(range(first, min(first + size, n_agents)))
        if not ids:
            raise ConfigError(
                f"--ids {text!r}: host {host!r} has slice {first}..{first + size - 1}, past the "
                f"graph's agents 0..{n_agents - 1}"
            )
        return ids
    ids = parse_ids(text)
    outside = [i for i in ids if i >= n_agents]
    if outside:
        raise ConfigError(
            f"--ids {text!r}: agents {span(outside)} are not in the graph "
            f"(agents 0..{n_agents - 1})"
        )
    return ids


def slices(n_agents: int, size: int) -> list[tuple[int, ...]]:
    """Agents 0 … N − 1 cut into ⌈N / size⌉ slices of consecutive ids whose sizes differ by at
    most one (a geometric graph numbers its agents by x coordinate: the slices are strips)."""
    if size < 1:
        raise ConfigError(f"--agents-per-process {size}: must be >= 1")
    parts = -(-n_agents // size)
    base, extra = divmod(n_agents, parts)
    out, at = [], 0
    for p in range(parts):
        width = base + (1 if p < extra else 0)
        out.append(tuple(range(at, at + width)))
        at += width
    return out


def process_slices(setting: int | str, n_agents: int) -> list[tuple[int, ...]]:
    """The agents of each process of ``run`` for ``runtime.agents_per_process``: K (slices of at
    most K, :func:`slices`), or ``auto``, one slice per core of this host."""
    if setting == "auto":
        cores = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
        return slices(n_agents, -(-n_agents // cores))
    if isinstance(setting, bool) or not isinstance(setting, int):
        raise ConfigError(f"runtime.agents_per_process {setting!r}: a number >= 1 or 'auto'")
    return slices(n_agents, setting)
