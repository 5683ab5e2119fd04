"""What a command reports: the :class:`Report` it is given, and the :class:`Summary` of a run.

A :class:`Summary` is the same for ``simulate`` and ``run``: the final figures of
:class:`dat_runtime.results.Final`, the run's size and where its results are.  A networked run
adds its network totals, the monitor's restarts and the launcher's fault summary, all read back
from the ``summary.json`` the monitor wrote (:func:`read_summary`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from dat_runtime import results
from dat_runtime.core.params import Params
from dat_runtime.results import Final

__all__ = ["Report", "Summary", "NetworkTotals", "default_out", "final_of", "read_summary"]


class Report(Protocol):
    """Where the application layer sends what the user sees while a command runs."""

    def status(self, text: str) -> None:
        """One line of status (a URL to open, what a process is waiting for)."""

    def steps(self, total: int) -> AbstractContextManager[Callable[[int], None]]:
        """Progress over ``total`` steps: the context gives the callback taking steps done."""

    def summary(self, summary: Summary) -> None:
        """The run's figures, as soon as its results are written (before a served dashboard is
        waited on)."""


@dataclass(frozen=True)
class NetworkTotals:
    """Message counts of a networked run, summed over agents (``summary.json`` ``network``)."""

    injected_drops: int
    lost: int
    late: int
    invalid: int
    missing_telemetry: int


@dataclass(frozen=True)
class Summary:
    """What a command prints at its end."""

    params: Params
    final: Final
    mode: str  # the simulate mode, or "run (<clock>)"
    trials: int
    steps: int
    elapsed_s: float
    out: Path
    network: NetworkTotals | None = None  # the networked run only, as are the fields below
    monitor_restarts: int = 0
    recovery: dict[str, Any] = field(default_factory=dict)
    faults: dict[str, Any] | None = None


def default_out(kind: str) -> Path:
    """``results/<kind>-<local time>``: where a command writes when ``--out`` is not given."""
    return Path("results") / time.strftime(f"{kind}-%Y%m%d-%H%M%S")


def final_of(summary: dict[str, Any]) -> Final:
    """The :class:`Final` figures of a ``summary.json`` (which writes NaN as null)."""
    return Final(**{k: math.nan if v is None else v for k, v in summary["final"].items()})


def read_summary(
    out: Path, params: Params, *, mode: str, steps: int, elapsed_s: float, monitor_restarts: int
) -> Summary:
    """The :class:`Summary` of the networked run whose results are in ``out``."""
    summary = results.read_summary(out)
    net = summary["network"]
    per_agent = net["per_agent"]
    return Summary(
        params=params,
        final=final_of(summary),
        mode=mode,
        trials=1,
        steps=steps,
        elapsed_s=elapsed_s,
        out=out,
        network=NetworkTotals(
            injected_drops=sum(per_agent["injected_drops"]),
            lost=sum(per_agent["lost"]),
            late=sum(per_agent["late"]),
            invalid=sum(per_agent["invalid"]),
            missing_telemetry=net["missing_telemetry"],
        ),
        monitor_restarts=monitor_restarts,
        recovery=summary.get("recovery", {}),
        faults=summary.get("faults"),
    )
