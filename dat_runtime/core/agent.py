"""One agent's local computation (docs/design.md §2): Kalman filter, predictors, decision, plant.

An :class:`AgentCore` is pure: it gets its measurement and its neighbours' predictions from whoever
drives it (the in-process network, an agent process over Zenoh, a scripted test) and returns what to
publish.  Each step ``m`` is two calls::

    outgoing = agent.predict(m, z)          # eq4-4, eq4-2, eq4-3: x̂_i(m+τ|m) to publish
    agent.decide_and_apply(m, inbox)        # eq4-1, eq4-5; inbox: neighbour id -> x̂_j or None
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.lib.stride_tricks import as_strided
from numpy.typing import NDArray

from dat_runtime.core.delay import DelayLine
from dat_runtime.core.kalman import NumpyScalarKalman, ScalarKalman
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import PredictorInputs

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
        ``command``, docs/design.md §3); by default the agent has its own.
        """
        i = agent_id
        self.id = i
        self.mode = mode
        self._v = PredictorInputs(params.inputs[i], params.tau)  # per step m: v(m−1), v(m), …
        self._h = float(params.h[i])
        self.x = params.x0[i].astype(np.float64).copy()  # x_i(m), the plant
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
            command = DelayLine(params.tau, (params.stages,), keep_sum=False)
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
        # the per-step path is a few dozen numpy calls on short arrays, and their fixed cost is
        # what an agent process spends its step on: buffers, views made once, and plain floats
        self._kalman = mode.uses_kalman
        self._predictor = mode.uses_predictor and params.tau > 0
        self._k_r, self._alpha_f = float(params.k_r), float(params.alpha)
        self._eps_f = float(params.eps)
        self._eps = np.array(self._eps_f)  # numpy multiplies by a 0-d array faster than by a float
        # eq4-2 tracks x̂(m+1|m); eq4-2 and eq4-5 add the same u(m) to x̂ and to x, so the
        # predictor's error e(m) = x(m) − x̂(m|m−1) only decays, e(m+1) = (1 − k_x) e(m), and
        # x̂(m+τ|m) = x̂(m+1|m) + Σ_{l=1}^{τ−1} u(m+l) = s(m) − e(m+1), where
        # s(m) = x(m) + Σ_{l=0}^{τ−1} u(m+l) is the plant with every decision in flight:
        # s(m+1) = s(m) + u(m+τ).  Three numpy calls per step where eq4-2 and eq4-3 as written,
        # with the delay line's sums, take eight.
        self._e = self.x - params.x_hat0[i].astype(np.float64)
        self._decay = np.array(1.0 - float(params.k_x))
        self._s = self.x + command.pending().sum(axis=0) if self._predictor else None
        # what is published, with r̂(m+τ|m) in front: [x̂^0, x̂^1 … x̂^n] (x̂^0 := r̂, eq4-1), so
        # that (x̂^{p−1}, x̂^p) for p = 1 … n are the two rows of one strided view of it
        self._out = np.zeros(params.stages + 1)
        self.x_out = self._out[1:]  # x̂_i(m+τ|m) as published at step m (overwritten next step)
        step = self._out.strides[0]
        self._pairs = as_strided(
            self._out, shape=(2, params.stages), strides=(step, step), writeable=False
        )
        self._coef: list[NDArray[np.float64]] = []  # (α, −(ε k + α)) for k delivered predictions
        self._u, self._acc = np.zeros(params.stages), np.zeros(params.stages)

    def prepare(self, m: int) -> None:
        """Make step m's predictor inputs now (their table's chunk from m on), so that step m's
        ``predict`` later costs what any step's does; the state is unchanged."""
        self._v[m]

    def predict(self, m: int, z: float | None) -> NDArray[np.float64]:
        """Step m, first half: estimate the reference and predict to m+τ; returns x̂_i(m+τ|m).

        The array returned is this agent's buffer, valid until the next ``predict``.
        ``z = None``: no measurement this step (an external sensor was silent); the Kalman filter
        only predicts, and the filter-less modes keep their last value.
        """
        v_prev, v_now, v_ahead = self._v[m]  # v(m−1), v(m), Σ_{l=1}^{τ−1} v(m+l)
        if not self._kalman:
            if z is not None:
                self.r_est = z / self._h
            elif self.r_est != self.r_est:  # nothing measured yet: start from the initial estimate
                self.r_est = self.kf.r_hat
        elif m >= 1:
            self.r_est = self.kf.step(v_prev, z)  # eq4-4
        else:
            self.r_est = self.kf.r_hat  # r̂(0): the configured initial estimate
        if self._predictor:
            r_pred1 = self.r_pred1
            self.r_pred1 = r_pred1 = r_pred1 + self._k_r * (self.r_est - r_pred1) + v_now
            self._out[0] = r_pred1 + v_ahead  # eq4-3 for r̂(m+τ|m)
            # eq4-2 and eq4-3: x̂(m+τ|m) = x̂(m+1|m) + Σ_{l=1}^{τ−1} u(m+l)
            #                            = s(m) − e(m+1)
            e = self._e
            e *= self._decay
            np.subtract(self._s, e, out=self.x_out)
        else:
            self._out[0] = self.r_est
            np.copyto(self.x_out, self.x)
        return self.x_out

    def decide_and_apply(self, m: int, inbox: Mapping[int, NDArray[np.float64] | None]) -> None:
        """Step m, second half: decide u(m+τ) from the delivered predictions, apply u(m).

        eq4-1 as :func:`~dat_runtime.core.algorithm.decide`, regrouped for one agent:
        u^p = α x̂_i^{p−1} − (ε Σ_j θ_ij + α) x̂_i^p + ε Σ_j θ_ij x̂_j^p  (x̂_i^0 := r̂_i).
        """
        # θ_ij(m) = 1, summed in the inbox's order (every transport lists neighbours by id)
        delivered = [x_j for x_j in inbox.values() if x_j is not None]
        u, acc = self._u, self._acc
        np.dot(self._coefficients(len(delivered)), self._pairs, out=u)
        if delivered:
            if len(delivered) == 1:
                np.multiply(delivered[0], self._eps, out=acc)
            else:
                np.add(delivered[0], delivered[1], out=acc)
                for x_j in delivered[2:]:
                    acc += x_j
                acc *= self._eps
            u += acc
        if self.line is None:
            self.x += u  # τ = 0: applied in the step it is made
        else:
            self.x += self.line.applied  # eq4-5: x(m+1) = x(m) + u(m)
            self.line.push(u)
            if self._s is not None:
                self._s += u  # s(m+1) = s(m) + u(m+τ)

    def _coefficients(self, delivered: int) -> NDArray[np.float64]:
        """(α, −(ε k + α)) for k = ``delivered``: the weights of x̂_i^{p−1} and x̂_i^p in eq4-1."""
        coef = self._coef
        while len(coef) <= delivered:
            coef.append(np.array([self._alpha_f, -(self._eps_f * len(coef) + self._alpha_f)]))
        return coef[delivered]
