"""The vectorised simulator: the core's equations over all agents and Monte Carlo trials at once.

State arrays have one row per (trial, agent) — row ``t·N + i`` — and one column per stage.  The
consensus term Σ_j θ_ij(m) a_ij (x̂_i − x̂_j) is one sparse product with the delivered Laplacian L̃(m):
each step keeps only the delivered directed links of every trial (θ = 1) in one block-diagonal CSR
matrix, so the work is proportional to the links that carry a packet, and no dense N×N matrix is
ever formed.

The per-step order and every equation are those of :class:`dat_runtime.core.agent.AgentCore`
(DESIGN §2); the drop and noise draws are the same counter-based values (DESIGN §3), so trial 0 of a
run equals the per-agent network with the same seed.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from dat_runtime.core import drops
from dat_runtime.core.algorithm import decide, predict_reference, predict_state
from dat_runtime.core.delay import DelayLine
from dat_runtime.core.kalman import kalman_step
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import ReferenceModel, input_table

__all__ = ["SimResult", "simulate"]

_CHUNK = 256  # steps of the input schedule tabulated at a time


@dataclass
class SimResult:
    """Records of every step: arrays (T, M, N); ``stages`` (T, M, N, n) when asked for."""

    x: NDArray[np.float64] | None  # x_i^n(k)
    r: NDArray[np.float64] | None  # r_i(k)
    r_hat: NDArray[np.float64] | None  # reference estimate used at step k
    stages: NDArray[np.float64] | None
    final_x: NDArray[np.float64]  # (M, N, n) x(T)


class _DeliveredLaplacian:
    """L̃(m): the block-diagonal Laplacian of the delivered directed links of every trial.

    Row t·N + i holds d̃_i(m) = Σ_j θ_ij(m) a_ij on the diagonal and −θ_ij(m) a_ij off it, so
    L̃(m) x̂ = Σ_j θ_ij a_ij (x̂_i − x̂_j) in one sparse product.  Only delivered links are stored.
    """

    def __init__(self, params: Params, trials: int, seed: int) -> None:
        n, edges = params.n_agents, params.edges
        n_edges = len(edges)
        e_idx = np.arange(n_edges)
        diag = np.arange(n)
        # each row: its diagonal slot first, then the senders j of its directed links (i <- j)
        rows = np.concatenate([diag, edges[:, 0], edges[:, 1]])
        cols = np.concatenate([diag, edges[:, 1], edges[:, 0]])
        is_off = np.concatenate([np.zeros(n, bool), np.ones(2 * n_edges, bool)])
        edge = np.concatenate([np.zeros(n, np.int64), e_idx, e_idx])
        direction = np.concatenate([np.zeros(n, np.int64), e_idx, e_idx + n_edges])
        order = np.lexsort((cols, is_off, rows))
        rows, cols, is_off = rows[order], cols[order], is_off[order]
        edge, direction = edge[order], direction[order]
        width = len(rows)  # entries per trial
        idx = np.int32 if trials * width < 2**31 - 1 else np.int64
        row_start = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))[:-1]])
        t = np.arange(trials)
        self._indices = (cols[None, :] + (t * n)[:, None]).ravel().astype(idx)
        self._row_start = (row_start[None, :] + (t * width)[:, None]).ravel()
        self._shape = (trials * n, trials * n)
        self._idx = idx
        tt = t[:, None]
        if params.drop_model == "per-link":
            # both directions of a link share one draw: entry (t, i <- j) reads θ of edge {i, j}
            self._keys = drops.link_keys(seed, tt, edges[None, :, 0], edges[None, :, 1], "per-link")
            self._thresh = drops.threshold(params.drop_prob)
            source, per_trial = edge, n_edges
        else:
            senders = np.concatenate([edges[:, 1], edges[:, 0]])
            receivers = np.concatenate([edges[:, 0], edges[:, 1]])
            self._keys = drops.link_keys(
                seed, tt, receivers[None, :], senders[None, :], "per-direction"
            )
            self._thresh = drops.threshold(np.concatenate([params.drop_prob] * 2))
            source, per_trial = direction, 2 * n_edges
        # where each stored entry reads its θ; diagonal slots read a constant True at the end
        take = source[None, :] + (t * per_trial)[:, None]
        take[:, ~is_off] = trials * per_trial
        self._take = take.ravel()
        self._minus_ones = np.full(trials * width, -1.0)

    def at(self, m: int) -> sp.csr_matrix:
        """L̃(m) for step m (a pure function of m)."""
        theta = drops.delivered_at(self._keys, self._thresh, m).ravel()
        mask = np.take(np.append(theta, True), self._take)
        indices = np.compress(mask, self._indices)
        counts = np.add.reduceat(mask.view(np.uint8), self._row_start, dtype=self._idx)
        indptr = np.zeros(counts.size + 1, dtype=self._idx)
        np.cumsum(counts, out=indptr[1:])
        data = self._minus_ones[: indices.size].copy()
        data[indptr[:-1]] = counts - 1  # the diagonal slot: d̃_i = delivered senders of row i
        return sp.csr_matrix((data, indices, indptr), shape=self._shape)


def simulate(
    params: Params,
    *,
    trials: int,
    steps: int,
    seed: int,
    mode: Mode = Mode.FULL,
    record: bool = True,
    all_stages: bool = False,
    progress: Callable[[int], None] | None = None,
) -> SimResult:
    """Run M = ``trials`` Monte Carlo trials of the algorithm for T = ``steps`` steps."""
    n_agents, n, tau = params.n_agents, params.stages, params.tau
    rows = trials * n_agents
    trial_of = np.repeat(np.arange(trials), n_agents)
    agent_of = np.tile(np.arange(n_agents), trials)

    def per_row(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.tile(np.asarray(a, dtype=np.float64), (trials,) + (1,) * (np.ndim(a) - 1))

    h, phi, psi = per_row(params.h), per_row(params.phi), per_row(params.psi)
    x = per_row(params.x0)
    x_hat1 = per_row(params.x_hat0)
    r_hat, p_kf = per_row(params.r_hat0), per_row(params.p0)
    r_pred1 = per_row(params.r_pred0)
    line = DelayLine(tau, (rows, n)) if tau > 0 else None
    ref = ReferenceModel(seed, trial_of, agent_of, per_row(params.r0), h, phi, psi)
    laplacian = _DeliveredLaplacian(params, trials, seed)
    use_kf, use_pred = mode.uses_kalman, mode.uses_predictor and tau > 0

    rec_x = np.empty((steps, rows)) if record else None
    rec_r = np.empty((steps, rows)) if record else None
    rec_rh = np.empty((steps, rows)) if record else None
    rec_st = np.empty((steps, rows, n)) if record and all_stages else None

    x_out = np.empty_like(x)
    u_new = np.empty_like(x)
    report_every = max(1, steps // 100)
    v_tab = np.zeros((0, n_agents))
    k_tab = 0

    def draws(m: int) -> tuple[sp.csr_matrix, tuple[NDArray, NDArray]]:
        return laplacian.at(m), ref.noise(m)

    # The draws are pure functions of the step (DESIGN §3), so a second thread prepares step m+1's
    # delivered links and noise while this one computes step m (numpy releases the GIL).
    pool = ThreadPoolExecutor(max_workers=1)
    upcoming = pool.submit(draws, 0)
    for m in range(steps):
        lap, noise = upcoming.result()
        if m + 1 < steps:
            upcoming = pool.submit(draws, m + 1)
        if m + tau >= k_tab + len(v_tab):  # tabulate v(k) for k in [m − 1, m + CHUNK + τ)
            k_tab = max(m - 1, 0)
            v_tab = input_table(list(params.inputs), k_tab, m + _CHUNK + tau + 1)

        def v(k: int, tab: NDArray[np.float64] = v_tab, k0: int = k_tab) -> NDArray[np.float64]:
            return np.tile(tab[k - k0], trials)

        z = ref.measure(m, noise)
        if not use_kf:
            r_est = z / h
        elif m >= 1:
            r_hat, p_kf, _ = kalman_step(r_hat, p_kf, v(m - 1), z, phi, psi, h)  # eq4-4
            r_est = r_hat
        else:
            r_est = r_hat  # r̂(0): the configured initial estimate
        if use_pred:
            r_pred1 = predict_reference(r_pred1, r_est, v(m), params.k_r)
            ahead_v = v_tab[m + 1 - k_tab : m + tau - k_tab].sum(axis=0)
            r_out = r_pred1 + np.tile(ahead_v, trials)  # eq4-3 for r̂(m+τ|m)
            predict_state(x_hat1, x, line.applied, params.k_x, out=x_hat1)  # eq4-2
            np.add(x_hat1, line.ahead_sum, out=x_out)  # eq4-3: x̂(m+τ|m)
        else:
            r_out = r_est
            np.copyto(x_out, x)
        if record:
            rec_x[m] = x[:, -1]
            rec_r[m] = ref.r
            rec_rh[m] = r_est
            if rec_st is not None:
                rec_st[m] = x
        cons = lap @ x_out  # Σ_j θ_ij a_ij (x̂_i − x̂_j)
        decide(x_out, r_out, cons, params.eps, params.alpha, out=u_new)  # eq4-1
        if line is None:
            x += u_new
        else:
            x += line.applied  # eq4-5
            line.push(u_new)
        ref.advance(m, v(m), noise)
        if progress is not None and (m + 1) % report_every == 0:
            progress(m + 1)
    pool.shutdown()

    def shaped(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        return None if a is None else a.reshape(steps, trials, n_agents, *a.shape[2:])

    return SimResult(
        x=shaped(rec_x),
        r=shaped(rec_r),
        r_hat=shaped(rec_rh),
        stages=shaped(rec_st),
        final_x=x.reshape(trials, n_agents, n),
    )
