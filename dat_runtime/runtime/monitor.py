"""The monitor's bookkeeping: telemetry in, the results directory out (the same as ``simulate``).

:class:`TraceAssembler` holds every (step, agent) telemetry vector it is given, tells how far the
run has got, computes the live figures of the newest complete step — r̄(k), ‖r̄(k) 1 − x^n(k)‖ and
the bound δ(k) = (α/β)^n ‖r̃(k)‖ — and writes ``summary.json`` and ``trace.parquet`` as trial 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime import results
from dat_runtime.core import theory
from dat_runtime.core.params import Params
from dat_runtime.runtime import telemetry

__all__ = ["Live", "TraceAssembler"]


@dataclass(frozen=True)
class Live:
    step: int  # newest step with telemetry from every agent (−1: none yet)
    error: float  # ‖r̄(k) 1 − x^n(k)‖
    delta: float  # (α/β)^n ‖r̃(k)‖


class TraceAssembler:
    def __init__(self, params: Params, steps: int) -> None:
        self.params = params
        self.steps = steps
        n_agents, n = params.n_agents, params.stages
        self.stages = np.full((steps, n_agents, n), np.nan)
        self.r = np.full((steps, n_agents), np.nan)
        self.r_hat = np.full((steps, n_agents), np.nan)
        self.have = np.zeros((steps, n_agents), dtype=bool)
        self.counters = np.zeros((n_agents, len(telemetry.COUNTERS)), dtype=np.int64)
        self.rejected = 0  # payloads that did not fit (wrong count, step or agent out of range)
        self.duplicates = 0
        self._complete_upto = -1
        self.theory = theory.analyse(params)
        self._ratio_n = self.theory.ratio**n

    def add(self, agent: int, step: int, values: NDArray[np.float64]) -> bool:
        """Store one telemetry vector; False (and counted) if it does not belong to this run."""
        if not (0 <= agent < self.params.n_agents and 0 <= step < self.steps):
            self.rejected += 1
            return False
        try:
            tel = telemetry.unpack(values, self.params.stages)
        except ValueError:
            self.rejected += 1
            return False
        if self.have[step, agent]:
            self.duplicates += 1
            return False
        self.stages[step, agent] = tel.x
        self.r[step, agent] = tel.r
        self.r_hat[step, agent] = tel.r_hat
        self.have[step, agent] = True
        self.counters[agent] = [tel.counters[c] for c in telemetry.COUNTERS]
        return True

    def complete_upto(self) -> int:
        """The newest step k such that every step ≤ k has telemetry from every agent."""
        k = self._complete_upto
        while k + 1 < self.steps and self.have[k + 1].all():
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

    def missing(self) -> int:
        return int((~self.have).sum())

    def write(
        self, out: Path, *, config: dict[str, Any], source: dict[str, Any], all_stages: bool = False
    ) -> results.Final:
        """Write the results directory; steps an agent never reported stay NaN in the trace."""
        k = self.steps - 1
        final = results.final_figures(
            self.params, self.theory, self.stages[k : k + 1, :, -1], self.r[k : k + 1], k
        )
        network = {c: self.counters[:, idx].tolist() for idx, c in enumerate(telemetry.COUNTERS)}
        results.write(
            out,
            config=config,
            params=self.params,
            th=self.theory,
            final=final,
            source={
                **source,
                "network": {
                    "per_agent": network,
                    "missing_telemetry": self.missing(),
                    "rejected_telemetry": self.rejected,
                },
            },
            x=self.stages[:, None, :, -1],
            r=self.r[:, None, :],
            r_hat=self.r_hat[:, None, :],
            stages=self.stages[:, None] if all_stages else None,
        )
        return final
