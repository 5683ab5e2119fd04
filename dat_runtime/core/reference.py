"""Reference signals of eq3-4: r_i(k+1) = r_i(k) + v_i(k) + w_i(k),  z_i(k) = h_i r_i(k) + ϑ_i(k).

The known input v_i is a :class:`Schedule`: a sum of windows (constant over [start, stop)) and
exponentially decaying terms.  Every schedule has a finite total Σ_k v_i(k), so E[r_i(k)] converges
to r_i* = r_i(0) + Σ_k v_i(k), as Assumption ass2(i) asks.

:class:`ReferenceModel` draws w and ϑ counter-based (docs/design.md §3) for any batch of
(trial, agent) rows, so a single agent (a batch of one) and the simulator produce identical
references.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dat_runtime.core import rng

__all__ = ["Exponential", "ReferenceModel", "Schedule", "Window", "input_table"]


@dataclass(frozen=True)
class Window:
    """v(k) = value for start ≤ k < stop."""

    value: float
    start: int
    stop: int

    def values(self, k: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.where((k >= self.start) & (k < self.stop), self.value, 0.0)

    def total(self) -> float:
        return self.value * max(self.stop - self.start, 0)


@dataclass(frozen=True)
class Exponential:
    """v(k) = amplitude · rate^(k − start) for k ≥ start, with 0 ≤ rate < 1."""

    amplitude: float
    rate: float
    start: int = 0

    def values(self, k: NDArray[np.int64]) -> NDArray[np.float64]:
        steps = np.maximum(k - self.start, 0).astype(np.float64)
        return np.where(k >= self.start, self.amplitude * self.rate**steps, 0.0)

    def total(self) -> float:
        return self.amplitude / (1.0 - self.rate)


@dataclass(frozen=True)
class Schedule:
    """A known input schedule v_i: the sum of its terms (no terms: v_i = 0)."""

    terms: tuple[Window | Exponential, ...] = ()

    def values(self, k: ArrayLike) -> NDArray[np.float64]:
        k = np.asarray(k, dtype=np.int64)
        out = np.zeros(k.shape)
        for term in self.terms:
            out += term.values(k)
        return out

    def total(self) -> float:
        return float(sum(term.total() for term in self.terms))


class ScheduleCache(rng.StepTable[float]):
    """v(k) of one schedule for one agent's steps, a chunk of steps at a time (the same values,
    elementwise, as :meth:`Schedule.values`; an agent needs a few per step, and numpy's per-call
    cost would dominate)."""

    def __init__(self, schedule: Schedule, chunk: int = 4096) -> None:
        super().__init__(lambda steps: schedule.values(steps.astype(np.int64)).tolist(), chunk)

    value = rng.StepTable.__getitem__  # v(k)


class PredictorInputs(rng.StepTable[tuple[float, float, float]]):
    """Per step m, what one agent's filter and predictors take of its schedule:
    (v(m−1), v(m), Σ_{l=1}^{τ−1} v(m+l)), a chunk of steps at a time (v(−1) is the schedule's:
    0 for any schedule that starts at step 0 or later; the filter takes v(m−1) from m = 1 on).

    The sum is made in order of l, as Python's ``sum`` of the window would (the same value).
    """

    def __init__(self, schedule: Schedule, tau: int, chunk: int = 4096) -> None:
        def rows(steps: NDArray[np.uint64]) -> list[tuple[float, float, float]]:
            k0, count = int(steps[0]), len(steps)
            v = schedule.values(np.arange(k0 - 1, k0 + count + max(tau, 1) - 1))  # from v(k0 − 1)
            ahead = np.zeros(count)
            for lag in range(1, tau):
                ahead += v[1 + lag : 1 + lag + count]
            rows = zip(v[:count].tolist(), v[1 : count + 1].tolist(), ahead.tolist(), strict=True)
            return list(rows)

        super().__init__(rows, chunk)


def input_table(schedules: list[Schedule], k0: int, k1: int) -> NDArray[np.float64]:
    """v_i(k) for k in [k0, k1) and every agent i, shape (k1 − k0, N); shared schedules once."""
    out = np.zeros((k1 - k0, len(schedules)))
    k = np.arange(k0, k1)
    groups: dict[Schedule, list[int]] = {}
    for i, s in enumerate(schedules):
        groups.setdefault(s, []).append(i)
    for s, agents in groups.items():
        if s.terms:
            out[:, agents] = s.values(k)[:, None]
    return out


class ReferenceModel:
    """The true references and measurements of a batch of (trial, agent) rows (eq3-4)."""

    def __init__(
        self,
        seed: int,
        trial: NDArray[np.int64],
        agent: NDArray[np.int64],
        r0: NDArray[np.float64],
        h: NDArray[np.float64],
        phi: NDArray[np.float64],
        psi: NDArray[np.float64],
    ) -> None:
        self.r = np.array(r0, dtype=np.float64)
        self._h = h
        self._sd_w = np.sqrt(phi)
        self._sd_v = np.sqrt(psi)
        self._key = rng.stream_key(seed, trial, rng.Channel.NOISE, agent)
        self._one = int(self._key[0]) if self._key.size == 1 else None  # one agent: scalar draws

    def noise_parameters(self) -> tuple[NDArray[np.uint64], NDArray, NDArray]:
        """(stream keys, √ψ, √φ) of every row: what :meth:`noise` draws from (a compiled copy)."""
        return self._key, self._sd_v, self._sd_w

    def noise(self, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(ϑ(k), w(k)), ϑ(k) ~ N(0, ψ) and w(k) ~ N(0, φ) independent: a pure function of k."""
        if self._one is not None:
            a, b = rng.normal_pair_int(self._one, k)
            n_v, n_w = np.array([a]), np.array([b])
        else:
            n_v, n_w = rng.normal_pair(self._key, k)
        n_v *= self._sd_v
        n_w *= self._sd_w
        return n_v, n_w

    def measure(self, k: int, noise: tuple[NDArray, NDArray] | None = None) -> NDArray[np.float64]:
        """z(k) = h r(k) + ϑ(k)  (eq3-4)."""
        n_v, _ = self.noise(k) if noise is None else noise
        return self._h * self.r + n_v

    def advance(self, k: int, v_k: float | NDArray[np.float64], noise: tuple | None = None) -> None:
        """r(k+1) = r(k) + v(k) + w(k)  (eq3-4)."""
        _, n_w = self.noise(k) if noise is None else noise
        self.r += v_k
        self.r += n_w
