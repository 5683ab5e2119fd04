"""The scalar Kalman filter of each agent on its noisy reference (eq4-4 a–e).

Two implementations of the same equations:

- :class:`ScalarKalman` — one agent, on filterpy's ``KalmanFilter`` (what an agent process runs);
- :func:`kalman_step` — all agents and trials at once in numpy (what the simulator runs).

Tests hold them equal step by step.  Time convention (docs/design.md §2): r̂_i(0), p_i(0) are
the configured initial estimates; for m ≥ 1 the filter predicts with v_i(m−1), φ_i and updates
with z_i(m).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["ScalarKalman", "NumpyScalarKalman", "kalman_step", "steady_state"]


def kalman_step(
    r_hat: NDArray[np.float64],
    p: NDArray[np.float64],
    v_prev: NDArray[np.float64],
    z: NDArray[np.float64],
    phi: NDArray[np.float64],
    psi: NDArray[np.float64],
    h: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One time update and one measurement update; returns (r̂(k+1), p(k+1), k(k+1))."""
    # eq4-4:a  r̂⁻(k+1) = r̂(k) + v(k)
    r_prior = r_hat + v_prev
    # eq4-4:b  p⁻(k+1) = p(k) + φ(k)
    p_prior = p + phi
    # eq4-4:c  k(k+1) = h p⁻ / (h² p⁻ + ψ)
    gain = h * p_prior / (h * h * p_prior + psi)
    # eq4-4:d  r̂(k+1) = r̂⁻ + k (z(k+1) − h r̂⁻)
    r_post = r_prior + gain * (z - h * r_prior)
    # eq4-4:e  p(k+1) = (1 − k h) p⁻
    p_post = (1.0 - gain * h) * p_prior
    return r_post, p_post, gain


def steady_state(phi: float, psi: float, h: float) -> tuple[float, float]:
    """Closed-form steady state of eq4-4 for constant φ, ψ, h: (prior variance p⁻∞, gain k∞).

    The stationary prior solves p⁻ = (1 − k h) p⁻ + φ with k = h p⁻ / (h² p⁻ + ψ), i.e.
    h² p⁻² − φ h² p⁻ − φ ψ = 0, whose positive root is p⁻∞ = (φ + √(φ² + 4 φ ψ / h²)) / 2.
    """
    p_prior = 0.5 * (phi + math.sqrt(phi * phi + 4.0 * phi * psi / (h * h)))
    return p_prior, h * p_prior / (h * h * p_prior + psi)


class ScalarKalman:
    """eq4-4 for one agent on filterpy: state r̂, input v (B = 1), measurement z = h r + ϑ."""

    def __init__(self, r_hat0: float, p0: float, h: float, phi: float, psi: float) -> None:
        from filterpy.kalman import KalmanFilter  # imported here: it loads all of SciPy

        kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
        kf.x = np.array([[r_hat0]])
        kf.P = np.array([[p0]])
        kf.F = np.array([[1.0]])
        kf.B = np.array([[1.0]])
        kf.H = np.array([[h]])
        kf.Q = np.array([[phi]])
        kf.R = np.array([[psi]])
        self._kf = kf

    @property
    def r_hat(self) -> float:
        """Posterior estimate r̂(k)."""
        return float(self._kf.x[0, 0])

    @property
    def p(self) -> float:
        """Posterior mean-squared error p(k)."""
        return float(self._kf.P[0, 0])

    @property
    def gain(self) -> float:
        """Kalman gain k(k) of the last update."""
        return float(self._kf.K[0, 0])

    def step(self, v_prev: float, z: float | None) -> float:
        """eq4-4:a–b (predict with v(k)), then eq4-4:c–e (update with z(k+1)); returns r̂(k+1).

        ``z = None`` (no measurement arrived) keeps the prior: r̂(k+1) = r̂⁻(k+1), p(k+1) = p⁻(k+1).
        """
        self._kf.predict(u=np.array([[v_prev]]))
        self._kf.update(None if z is None else np.array([[z]]))
        return self.r_hat


class NumpyScalarKalman:
    """:class:`ScalarKalman`'s interface on :func:`kalman_step` (numpy only, no SciPy).

    For lean agent processes (``runtime.kalman = "numpy"``); tests hold it equal to filterpy.
    """

    def __init__(self, r_hat0: float, p0: float, h: float, phi: float, psi: float) -> None:
        self._r, self._p, self._k = float(r_hat0), float(p0), 0.0
        self._h, self._phi, self._psi = float(h), float(phi), float(psi)

    @property
    def r_hat(self) -> float:
        return self._r

    @property
    def p(self) -> float:
        return self._p

    @property
    def gain(self) -> float:
        return self._k

    def step(self, v_prev: float, z: float | None) -> float:
        if z is None:  # no measurement: the prior (eq4-4:a–b only)
            self._r, self._p = self._r + v_prev, self._p + self._phi
            return self._r
        r, p, k = kalman_step(self._r, self._p, v_prev, z, self._phi, self._psi, self._h)
        self._r, self._p, self._k = float(r), float(p), float(k)
        return self._r
