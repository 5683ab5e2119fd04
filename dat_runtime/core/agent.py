"""One agent's local computation (DESIGN §2): Kalman filter, predictors, decision, plant.

An :class:`AgentCore` is pure: it gets its measurement and its neighbours' predictions from whoever
drives it (the in-process network, an agent process over Zenoh, a scripted test) and returns what to
publish.  Each step ``m`` is two calls::

    outgoing = agent.predict(m, z)          # eq4-4, eq4-2, eq4-3: x̂_i(m+τ|m) to publish
    agent.decide_and_apply(m, inbox)        # eq4-1, eq4-5; inbox: neighbour id -> x̂_j or None
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core.delay import DelayLine
from dat_runtime.core.kalman import NumpyScalarKalman, ScalarKalman
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import ScheduleCache

__all__ = ["AgentCore"]


class AgentCore:
    """The state of agent ``i`` and its two per-step operations."""

    def __init__(
        self,
        params: Params,
        agent_id: int,
        mode: Mode = Mode.FULL,
        kalman: str = "filterpy",
        command: DelayLine | None = None,
    ) -> None:
        """``kalman``: ``filterpy`` (default) or ``numpy`` (the same eq4-4 without SciPy).

        ``command``: the τ-step command channel decisions go through to the plant (a fault shim's
        ``command``, DESIGN §3); by default the agent has its own.
        """
        i = agent_id
        self.id = i
        self.mode = mode
        self._p = params
        self._v_cache = ScheduleCache(params.inputs[i])
        self._h = float(params.h[i])
        self.x = params.x0[i].astype(np.float64).copy()  # x_i(m), the plant
        self.x_hat1 = params.x_hat0[i].astype(np.float64).copy()  # x̂_i(m|m−1)
        self.r_pred1 = float(params.r_pred0[i])  # r̂_i(m|m−1)
        kf_class = {"filterpy": ScalarKalman, "numpy": NumpyScalarKalman}[kalman]
        self.kf = kf_class(
            float(params.r_hat0[i]),
            float(params.p0[i]),
            self._h,
            float(params.phi[i]),
            float(params.psi[i]),
        )
        if command is None and params.tau > 0:
            command = DelayLine(params.tau, (params.stages,))
        elif command is not None and (command.tau, command.applied.shape) != (
            params.tau,
            (params.stages,),
        ):
            raise ValueError(
                f"command channel of delay {command.tau} and shape {command.applied.shape}, the "
                f"run has tau = {params.tau} and {params.stages} stages"
            )
        self.line = command  # decisions in flight to the plant: u(m) … u(m+τ−1)
        self.r_est = float("nan")  # the reference value decisions use at step m (r̂(m) or z/h)
        self.x_out = self.x.copy()  # what was published at step m
        self._r_out = float("nan")
        # the per-step path is a few dozen numpy calls on short arrays, and their fixed cost is
        # what an agent process spends its step on: buffers, and plain floats where they do
        self._kalman = mode.uses_kalman
        self._predictor = mode.uses_predictor and params.tau > 0
        self._k_r, self._alpha_f = float(params.k_r), float(params.alpha)
        # the array-side gains as 0-d arrays: numpy multiplies by them faster than by a Python float
        self._k_x, self._eps, self._alpha = (
            np.array(float(c)) for c in (params.k_x, params.eps, params.alpha)
        )
        self._own_gain: list[NDArray[np.float64]] = []  # −(ε k + α) for k delivered predictions
        self._u, self._sum, self._tmp = (np.zeros(params.stages) for _ in range(3))

    def predict(self, m: int, z: float | None) -> NDArray[np.float64]:
        """Step m, first half: estimate the reference and predict to m+τ; returns x̂_i(m+τ|m).

        ``z = None``: no measurement this step (an external sensor was silent); the Kalman filter
        only predicts, and the filter-less modes keep their last value.
        """
        if not self._kalman:
            if z is not None:
                self.r_est = z / self._h
            elif self.r_est != self.r_est:  # nothing measured yet: start from the initial estimate
                self.r_est = self.kf.r_hat
        elif m >= 1:
            self.r_est = self.kf.step(self._v_cache.value(m - 1), z)  # eq4-4
        else:
            self.r_est = self.kf.r_hat  # r̂(0): the configured initial estimate
        if self._predictor:
            v = self._v_cache.values(m, m + self._p.tau)  # v(m) … v(m+τ−1)
            r_pred1 = self.r_pred1
            self.r_pred1 = r_pred1 = r_pred1 + self._k_r * (self.r_est - r_pred1) + v[0]
            self._r_out = r_pred1 + sum(v[1:])  # eq4-3 for r̂(m+τ|m)
            # eq4-2: x̂(m+1|m) = x̂(m|m−1) + k_x (x(m) − x̂(m|m−1)) + u(m)   (as predict_state)
            x_hat1, gain = self.x_hat1, self._tmp
            np.subtract(self.x, x_hat1, out=gain)
            gain *= self._k_x
            x_hat1 += gain
            x_hat1 += self.line.applied
            self.x_out = x_hat1 + self.line.ahead_sum  # eq4-3: x̂(m+τ|m)
        else:
            self._r_out = self.r_est
            self.x_out = self.x.copy()
        return self.x_out

    def decide_and_apply(self, m: int, inbox: Mapping[int, NDArray[np.float64] | None]) -> None:
        """Step m, second half: decide u(m+τ) from the delivered predictions, apply u(m).

        eq4-1 as :func:`~dat_runtime.core.algorithm.decide`, regrouped for one agent:
        u = ε Σ_j θ_ij x̂_j − (ε Σ_j θ_ij + α) x̂_i + α (r̂, x̂_i^1, …, x̂_i^{n−1}).
        """
        x_out, u, acc = self.x_out, self._u, self._sum
        delivered = 0
        for j in sorted(inbox):
            x_j = inbox[j]
            if x_j is not None:  # θ_ij(m) = 1
                if delivered:
                    acc += x_j
                else:
                    np.copyto(acc, x_j)
                delivered += 1
        np.multiply(x_out, self._own(delivered), out=u)
        if delivered:
            acc *= self._eps
            u += acc
        shifted = self._tmp[1:]
        np.multiply(x_out[:-1], self._alpha, out=shifted)
        u[1:] += shifted
        u[0] += self._alpha_f * self._r_out
        if self.line is None:
            self.x += u  # τ = 0: applied in the step it is made
        else:
            self.x += self.line.applied  # eq4-5: x(m+1) = x(m) + u(m)
            self.line.push(u)

    def _own(self, delivered: int) -> NDArray[np.float64]:
        """−(ε k + α) for k = ``delivered``, as a 0-d array (made once for each k)."""
        gains = self._own_gain
        while len(gains) <= delivered:
            gains.append(np.array(-(float(self._eps) * len(gains) + self._alpha_f)))
        return gains[delivered]
