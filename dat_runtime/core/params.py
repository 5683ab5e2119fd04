"""Resolved run parameters: plain numpy values the algorithm needs, with no I/O and no validation.

:mod:`dat_runtime.config` validates user input and builds a :class:`Params`; the core, the simulator
and the agents only read it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core.drops import DropModel
from dat_runtime.core.reference import Schedule

__all__ = ["Mode", "Params"]


class Mode(enum.StrEnum):
    """What an agent decides from (Sec. sim of the paper and its ablations)."""

    FULL = "full"  # Kalman filter + state and reference predictors: the paper's algorithm
    NAIVE = "naive"  # raw x(m) and z(m)/h: the paper's Fig. 6-4 baseline
    NO_KF = "no-kf"  # predictors on z(m)/h instead of the Kalman estimate
    NO_PREDICTOR = "no-predictor"  # Kalman estimate, but no compensation of the delay

    @property
    def uses_kalman(self) -> bool:
        return self in (Mode.FULL, Mode.NO_PREDICTOR)

    @property
    def uses_predictor(self) -> bool:
        return self in (Mode.FULL, Mode.NO_KF)


@dataclass(frozen=True, eq=False)
class Params:
    """Everything one run of the algorithm needs.  Arrays are per agent unless noted."""

    n_agents: int
    edges: NDArray[np.int64]  # (E, 2), i < j
    drop_prob: NDArray[np.float64]  # (E,) p_ij, same order as edges
    drop_model: DropModel
    tau: int
    stages: int
    eps: float
    alpha: float
    k_x: float
    k_r: float
    h: NDArray[np.float64]
    phi: NDArray[np.float64]
    psi: NDArray[np.float64]
    r0: NDArray[np.float64]  # r_i(0)
    inputs: tuple[Schedule, ...]  # v_i
    x0: NDArray[np.float64]  # (N, n) x_i^p(0)
    x_hat0: NDArray[np.float64]  # (N, n) x̂_i^p(0|−1)
    r_hat0: NDArray[np.float64]  # Kalman r̂_i(0)
    p0: NDArray[np.float64]  # Kalman p_i(0)
    r_pred0: NDArray[np.float64]  # reference predictor r̂_i(0|−1)
    # beyond the paper (docs/beyond-the-paper.md): extra neighbour latency d in steps, and the
    # Gilbert–Elliott loss on top of θ as (p_good_to_bad, p_bad_to_good, loss_good, loss_bad)
    latency: int = 0
    burst: tuple[float, float, float, float] | None = None
    _neighbours: list[list[tuple[int, float]]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        nb: list[list[tuple[int, float]]] = [[] for _ in range(self.n_agents)]
        for (i, j), p in zip(self.edges.tolist(), self.drop_prob.tolist(), strict=True):
            nb[i].append((j, p))
            nb[j].append((i, p))
        for lst in nb:
            lst.sort()
        object.__setattr__(self, "_neighbours", nb)

    def neighbours(self, i: int) -> list[tuple[int, float]]:
        """Neighbours j of agent i with p_ij, in increasing j."""
        return self._neighbours[i]

    @property
    def r_star(self) -> NDArray[np.float64]:
        """r* = lim E[r(k)] = r(0) + Σ_k v(k)  (Sec. convAnal, Assumption ass2(i))."""
        return self.r0 + np.array([s.total() for s in self.inputs])
