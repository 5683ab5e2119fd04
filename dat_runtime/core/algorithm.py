"""The paper's per-step equations for any batch shape (the simulator's numpy engine).

Shapes: stage arrays are ``(..., n)``, reference values ``(...)``.  ``out`` arguments let the
simulator work in place; results are identical either way.  One agent's
:class:`~dat_runtime.core.agent.AgentCore` computes the same equations regrouped for a single row
(fewer numpy calls per step); tests hold the two equal.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["decide", "predict_reference", "predict_state"]

Array = NDArray[np.float64]


def predict_state(
    x_hat1: Array, x: Array, u_now: Array, k_x: float, out: Array | None = None
) -> Array:
    """eq4-2 (with k−τ → m, as eq5-2): x̂(m+1|m) = x̂(m|m−1) + k_x (x(m) − x̂(m|m−1)) + u(m)."""
    gain = np.subtract(x, x_hat1)
    gain *= k_x
    out = np.add(x_hat1, gain, out=out)  # safe when out is x_hat1
    out += u_now
    return out


def predict_reference(r_pred1: Array, r_hat: Array, v_now: Array, k_r: float) -> Array:
    """Reference predictor (after eq4-3): r̂(m+1|m) = r̂(m|m−1) + k_r (r̂(m) − r̂(m|m−1)) + v(m)."""
    return r_pred1 + k_r * (r_hat - r_pred1) + v_now


def decide(
    x_hat: Array, r_hat: Array, cons: Array, eps: float, alpha: float, out: Array | None = None
) -> Array:
    """eq4-1, every stage p at once, with x̂^0 := r̂:

    u^p = −ε Σ_j θ_ij a_ij (x̂_i^p − x̂_j^p) + α (x̂_i^{p−1} − x̂_i^p),
    where ``cons`` holds Σ_j θ_ij a_ij (x̂_i^p − x̂_j^p).
    """
    out = np.multiply(cons, -eps, out=out)
    out -= alpha * x_hat
    out[..., 1:] += alpha * x_hat[..., :-1]
    out[..., 0] += alpha * r_hat
    return out
