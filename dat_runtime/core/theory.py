"""What the paper proves about a configuration: admissible gains, Lemma lem4, Theorem theor:conv.

All on the expected graph Ḡ (L̄ = E[L̃], lem3).  Up to ``DENSE_MAX`` agents with numpy alone (the
monitor of a deployment needs no SciPy: the lean runtime install); above it sparse (SciPy, the
``sim`` extra), so it scales to large graphs.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import graph
from dat_runtime.core.params import Params

__all__ = ["DENSE_MAX", "Theory", "admissibility_violations", "analyse", "bound", "lemma4"]

DENSE_MAX = 2000  # agents up to which L̄ is dense and its spectrum numpy's eigh


def _scipy_sparse_linalg() -> ModuleType:
    """scipy.sparse.linalg, for graphs of more than DENSE_MAX agents (the ``sim`` extra)."""
    try:
        import scipy.sparse.linalg as spla
    except ImportError:
        raise ModuleNotFoundError(
            f"graph: more than {DENSE_MAX} agents need SciPy (pip install 'dat-runtime[sim]')",
            name="scipy",
        ) from None
    return spla


@dataclass(frozen=True)
class Theory:
    lambda2: float  # λ2(L̄)
    lambda_max: float  # λN(L̄)
    d_max: float  # d̄_max, the largest expected degree
    eps_max: float  # ε must be in (0, 1/(2 d̄_max))
    alpha_max: float  # α must be in (0, 1 − ε d̄_max)
    beta: float  # β = α + ε λ2(L̄)
    ratio: float  # α/β, the per-stage contraction of the disagreement
    rate: float  # spectral radius of M (eq5-15): the geometric rate of E[x] → x*


def analyse(params: Params) -> Theory:
    d_max = float(graph.expected_degrees(params.edges, params.n_agents, params.drop_prob).max())
    if params.n_agents <= DENSE_MAX:
        lap = graph.expected_laplacian_dense(params.edges, params.n_agents, params.drop_prob)
        spectrum = np.linalg.eigvalsh(lap)
        lam2, lam_max = float(spectrum[1]), float(spectrum[-1])
    else:
        eigsh = _scipy_sparse_linalg().eigsh
        lap = graph.expected_laplacian(params.edges, params.n_agents, params.drop_prob)
        lam2 = graph.algebraic_connectivity(lap)
        lam_max = float(eigsh(lap, k=1, which="LA", return_eigenvectors=False)[0])
    eps, alpha = params.eps, params.alpha
    beta = alpha + eps * lam2
    # eq5-15, eq5-18: eigenvalues of M are 1 − α − ε λ_i, 1 − k_x and 1 − k_r
    rate = max(
        abs(1 - alpha), abs(1 - alpha - eps * lam_max), abs(1 - params.k_x), abs(1 - params.k_r)
    )
    return Theory(
        lambda2=lam2,
        lambda_max=lam_max,
        d_max=d_max,
        eps_max=1.0 / (2.0 * d_max),
        alpha_max=1.0 - eps * d_max,
        beta=beta,
        ratio=alpha / beta,
        rate=rate,
    )


def admissibility_violations(params: Params) -> list[str]:
    """The hypotheses of lem4 / theor:conv that the gains break, one message each."""
    d_max = float(graph.expected_degrees(params.edges, params.n_agents, params.drop_prob).max())
    eps_max, alpha_max = 1.0 / (2.0 * d_max), 1.0 - params.eps * d_max
    out = []
    if not 0 < params.eps < eps_max:
        out.append(
            f"algorithm.epsilon = {params.eps:g} is outside (0, 1/(2 d̄_max)) = "
            f"(0, {eps_max:.6g}) with d̄_max = {d_max:.6g}"
        )
    if not 0 < params.alpha < alpha_max:
        out.append(
            f"algorithm.alpha = {params.alpha:g} is outside (0, 1 − ε d̄_max) = (0, {alpha_max:.6g})"
        )
    for name, k in (("k_x", params.k_x), ("k_r", params.k_r)):
        if not 0 < k < 1:
            out.append(f"algorithm.{name} = {k:g} is outside (0, 1)")
    return out


def lemma4(params: Params, stages: int | None = None) -> NDArray[np.float64]:
    """lem4: x^{p,*} = (αI + εL̄)^{−p} α^p r* for p = 1..n; returns shape (n, N)."""
    n = params.stages if stages is None else stages
    out = np.empty((n, params.n_agents))
    if params.alpha <= 0:  # αI + εL̄ is singular: lem4 says nothing (it needs α > 0)
        out.fill(np.nan)
        return out
    x = params.r_star.astype(np.float64)
    if params.n_agents <= DENSE_MAX:
        # L̄ = V diag(λ) Vᵀ, so x^{p,*} = V diag((α / (α + ελ))^p) Vᵀ r*
        lam, vec = np.linalg.eigh(
            graph.expected_laplacian_dense(params.edges, params.n_agents, params.drop_prob)
        )
        coef = vec.T @ x
        gain = params.alpha / (params.alpha + params.eps * lam)
        for p in range(n):
            coef = coef * gain
            out[p] = vec @ coef
        return out
    import scipy.sparse as sp

    splu = _scipy_sparse_linalg().splu
    lap = graph.expected_laplacian(params.edges, params.n_agents, params.drop_prob)
    solve = splu((params.alpha * sp.identity(params.n_agents) + params.eps * lap).tocsc()).solve
    for p in range(n):
        x = solve(params.alpha * x)  # eq5-23: x^{p,*} = (αI + εL̄)^{-1} α x^{p−1,*}
        out[p] = x
    return out


def bound(theory: Theory, r_star: NDArray[np.float64], stages: int) -> float:
    """theor:conv: ‖r̄* 1 − x^{n,*}‖ ≤ (α/β)^n ‖r̃*‖ with r̃* = r* − r̄* 1."""
    return float(theory.ratio**stages * np.linalg.norm(r_star - r_star.mean()))
