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

from dat_runtime.core.algorithm import decide, predict_reference, predict_state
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
        self._cons, self._diff, self._u = (np.zeros(params.stages) for _ in range(3))
        self.r_est = float("nan")  # the reference value decisions use at step m (r̂(m) or z/h)
        self.x_out = self.x.copy()  # what was published at step m
        self._r_out = float("nan")

    def _v(self, k0: int, k1: int) -> NDArray[np.float64]:
        return self._v_cache.window(k0, k1)

    def predict(self, m: int, z: float | None) -> NDArray[np.float64]:
        """Step m, first half: estimate the reference and predict to m+τ; returns x̂_i(m+τ|m).

        ``z = None``: no measurement this step (an external sensor was silent); the Kalman filter
        only predicts, and the filter-less modes keep their last value.
        """
        p, tau = self._p, self._p.tau
        if not self.mode.uses_kalman:
            if z is not None:
                self.r_est = z / self._h
            elif self.r_est != self.r_est:  # nothing measured yet: start from the initial estimate
                self.r_est = self.kf.r_hat
        elif m >= 1:
            self.r_est = self.kf.step(self._v_cache.value(m - 1), z)  # eq4-4
        else:
            self.r_est = self.kf.r_hat  # r̂(0): the configured initial estimate
        if self.mode.uses_predictor and tau > 0:
            v = self._v(m, m + tau)
            self.r_pred1 = float(predict_reference(self.r_pred1, self.r_est, v[0], p.k_r))
            self._r_out = self.r_pred1 + float(v[1:].sum())  # eq4-3 for r̂(m+τ|m)
            predict_state(self.x_hat1, self.x, self.line.applied, p.k_x, out=self.x_hat1)  # eq4-2
            self.x_out = self.x_hat1 + self.line.ahead_sum  # eq4-3: x̂(m+τ|m)
        else:
            self._r_out = self.r_est
            self.x_out = self.x.copy()
        return self.x_out

    def decide_and_apply(self, m: int, inbox: Mapping[int, NDArray[np.float64] | None]) -> None:
        """Step m, second half: decide u(m+τ) from the delivered predictions, apply u(m)."""
        x_out, cons, diff = self.x_out, self._cons, self._diff  # buffers: no arrays made per step
        cons.fill(0.0)
        for j in sorted(inbox):
            x_j = inbox[j]
            if x_j is not None:  # θ_ij(m) = 1
                cons += np.subtract(x_out, x_j, out=diff)
        p = self._p
        u_new = decide(x_out, np.float64(self._r_out), cons, p.eps, p.alpha, out=self._u)
        if self.line is None:
            self.x += u_new  # τ = 0: applied in the step it is made
        else:
            self.x += self.line.applied  # eq4-5: x(m+1) = x(m) + u(m)
            self.line.push(u_new)
