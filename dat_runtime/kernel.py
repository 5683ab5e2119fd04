"""Compiled kernels of the simulator's step (numba): the stage arrays touched once per step.

The numpy engine of :mod:`dat_runtime.sim` makes about a dozen passes over the (rows, n) stage
arrays per step, one per array operation; on a large graph the step is bound by those passes, not
by arithmetic.  These kernels fuse them: :func:`step_rows` does, for each row i in one pass,

1. Σ_j θ_ij(m) a_ij (x̂_i − x̂_j) over the delivered links of i (eq3-2, the consensus term),
2. the decision u(m+τ) of eq4-1, every stage at once,
3. the plant x(m+1) = x(m) + u(m) (eq4-5) and the τ-step delay line push (docs/design.md §2),
4. the state predictor for the next step, x̂(m+2|m+1) (eq4-2) and x̂(m+1+τ|m+1) (eq4-3),

writing the next step's predictions into a second buffer, since step m's are still read by the
neighbours (or, with a latency of d steps, step m − d's predictions are read from a ring of
them).  :func:`burst_keep` moves the Gilbert–Elliott chains and ANDs their verdict into θ(m), as
the fault shim does.  :func:`delivered` draws θ(m) with the same SplitMix64 hash as
:mod:`dat_runtime.core.rng` (integer arithmetic: bit-identical).  The equations and their order are
those of the numpy engine, so both agree to rounding (tests hold them to 1e-12).

Rows are split over the machine's cores (``prange``); each row writes only its own entries.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, uint64

__all__ = ["burst_keep", "delivered", "predict_rows", "step_rows"]

_GAMMA = uint64(0x9E3779B97F4A7C15)
_M1 = uint64(0xBF58476D1CE4E5B9)
_M2 = uint64(0x94D049BB133111EB)
_TWO_M53 = 2.0**-53
_ANGLE = 2.0 * math.pi * _TWO_M53


@njit(cache=True, inline="always")
def _mix(z):  # pragma: no cover - compiled
    z = (z ^ (z >> uint64(30))) * _M1
    z = (z ^ (z >> uint64(27))) * _M2
    return z ^ (z >> uint64(31))


@njit(cache=True, parallel=True)
def delivered(keys, thresh, step, out):  # pragma: no cover - compiled
    """out[k] = θ(step) for stream key k: bits53(key, step) ≥ thresh[k] (as drops.delivered_at)."""
    offset = uint64(step) * _GAMMA
    for k in prange(keys.size):
        out[k] = np.int64(_mix(keys[k] + offset) >> uint64(11)) >= thresh[k]


@njit(cache=True)
def burst_keep(k_move, k_loss, bad, probs, step, theta):  # pragma: no cover - compiled
    """Move every Gilbert–Elliott chain k to ``step`` and AND its verdict into ``theta[k]``.

    As the fault shim's ``BurstChannel.advance``: u = uniform(k_move, step) moves the state (bad
    stays bad unless u < p_bad_to_good; good turns bad if u < p_good_to_bad), then the message is
    kept if uniform(k_loss, step) ≥ the new state's loss.  ``probs`` = (p_good_to_bad,
    p_bad_to_good, loss_good, loss_bad); uniforms are bits53 · 2^−53 (exact, as rng.uniform).
    """
    offset = uint64(step) * _GAMMA
    p_gb = probs[0]
    p_bg = probs[1]
    loss_good = probs[2]
    loss_bad = probs[3]
    for k in range(bad.size):
        u = np.float64(_mix(k_move[k] + offset) >> uint64(11)) * _TWO_M53
        b = (u >= p_bg) if bad[k] else (u < p_gb)
        bad[k] = b
        loss = loss_bad if b else loss_good
        keep = np.float64(_mix(k_loss[k] + offset) >> uint64(11)) * _TWO_M53 >= loss
        theta[k] = theta[k] and keep


@njit(cache=True, inline="always")
def _reference_row(i, step, noise_key, model, state, inputs, use_kf, use_pred, k_r, seen):
    """The reference side of step m for row i, in the numpy engine's order (eq3-4, eq4-4, eq4-3).

    The noise (ϑ, w) as ``rng.normal_pair`` (Box–Muller on counters 2m, 2m + 1); z = h r + ϑ; the
    Kalman filter from step 1 (r̂(0) is the initial estimate), or z/h without one; the reference
    predictor and r̂(m+τ|m); then r(m+1) = r(m) + v(m) + w(m).  ``model`` = (h, φ, ψ, √ψ, √φ)
    per row, ``state`` = (r, r̂, p, r̂(m|m−1)) move on in place, ``inputs`` = (v(m−1), v(m),
    Σ_{l=1}^{τ−1} v(m+l)) per agent (row mod N), ``seen`` = (r(m), estimate used, r̂(m+τ|m)) out.
    Returns r̂(m+τ|m) (or the estimate without a predictor).
    """
    h = model[0]
    phi = model[1]
    psi = model[2]
    sd_v = model[3]
    sd_w = model[4]
    r = state[0]
    r_hat = state[1]
    p_kf = state[2]
    r_pred1 = state[3]
    v_prev = inputs[0]
    v_now = inputs[1]
    v_ahead = inputs[2]
    r_seen = seen[0]
    r_est = seen[1]
    r_out = seen[2]
    a = i % v_now.size
    u1 = (np.float64(_mix(noise_key[i] + uint64(2 * step) * _GAMMA) >> uint64(11)) + 0.5) * _TWO_M53
    angle = np.float64(_mix(noise_key[i] + uint64(2 * step + 1) * _GAMMA) >> uint64(11)) * _ANGLE
    rho = math.sqrt(-2.0 * math.log(u1))
    z = h[i] * r[i] + rho * math.cos(angle) * sd_v[i]
    if not use_kf:
        est = z / h[i]
    elif step >= 1:
        r_prior = r_hat[i] + v_prev[a]  # eq4-4:a
        p_prior = p_kf[i] + phi[i]  # eq4-4:b
        gain = h[i] * p_prior / (h[i] * h[i] * p_prior + psi[i])  # eq4-4:c
        est = r_prior + gain * (z - h[i] * r_prior)  # eq4-4:d
        r_hat[i] = est
        p_kf[i] = (1.0 - gain * h[i]) * p_prior  # eq4-4:e
    else:
        est = r_hat[i]
    r_est[i] = est
    out = est
    if use_pred:
        pred = r_pred1[i] + k_r * (est - r_pred1[i]) + v_now[a]
        r_pred1[i] = pred
        out = pred + v_ahead[a]
    r_out[i] = out
    r_seen[i] = r[i]
    r[i] = r[i] + v_now[a] + rho * math.sin(angle) * sd_w[i]
    return out


@njit(cache=True, parallel=True)
def predict_rows(x, x_hat1, applied, ahead, k_x, out):  # pragma: no cover - compiled
    """eq4-2 then eq4-3 for every row: x̂(m+1|m) in place in ``x_hat1``, x̂(m+τ|m) into ``out``."""
    rows, n = x.shape
    for i in prange(rows):
        for s in range(n):
            xh = x_hat1[i, s] + k_x * (x[i, s] - x_hat1[i, s]) + applied[i, s]
            x_hat1[i, s] = xh
            out[i, s] = xh + ahead[i, s]


@njit(cache=True, parallel=True)
def step_rows(
    step,
    links,
    theta,
    gains,
    flags,
    noise_key,
    model,
    state,
    inputs,
    seen,
    plant,
    x_cur,
    x_nb,
    x_next,
):  # pragma: no cover - compiled
    """Step m of every row; see the module docstring.

    ``links`` = (row_ptr, senders, theta_of): row i's directed links i <- j are the entries
    ``row_ptr[i]:row_ptr[i+1]`` of ``senders`` (row of j) and ``theta_of`` (index into ``theta``,
    θ(m) from :func:`delivered`).  ``gains`` = (ε, α, k_x, k_r); ``flags`` = (use the Kalman filter,
    use the predictor).  The reference arguments are those of :func:`_reference_row`.
    ``plant`` = (x, x̂(m+1|m), buf, ahead, head): ``buf`` (τ, rows, n) is the delay line with u(m) in
    slot ``head`` and ``ahead`` its look-ahead sum; with τ = 0, a (1, rows, n) buffer and head −1:
    the decision is applied at once.  ``x_cur`` holds step m's predictions x̂(m+τ|m) (x(m) without
    a predictor); ``x_nb`` those the neighbours' messages carry (``x_cur`` itself, or step m − d's
    with a latency of d steps); step m+1's are written into ``x_next``.
    """
    row_ptr = links[0]
    senders = links[1]
    theta_of = links[2]
    eps = gains[0]
    alpha = gains[1]
    k_x = gains[2]
    k_r = gains[3]
    use_kf = flags[0]
    use_pred = flags[1]
    x = plant[0]
    x_hat1 = plant[1]
    buf = plant[2]
    ahead = plant[3]
    head = plant[4]
    # (tuples are indexed, not unpacked: numba 0.68's parallel lowering loses writes made
    # through arrays unpacked from a tuple argument)
    rows, n = x.shape
    tau = buf.shape[0]
    nxt = (head + 1) % tau if head >= 0 else -1
    for i in prange(rows):
        r_out = _reference_row(i, step, noise_key, model, state, inputs, use_kf, use_pred, k_r,
                               seen)  # fmt: skip
        # Σ_j θ_ij a_ij (x̂_i^s − x̂_j^s) = d̃_i x̂_i^s − Σ_j θ_ij a_ij x̂_j^s (the delivered degree
        # d̃_i times the row, minus the delivered neighbours' sum, as the numpy engine's L̃ x̂),
        # the sum accumulated in row i of x_next (written last).  θ is a weight, not a branch: a
        # coin-flip branch per link costs more than the arithmetic.
        for s in range(n):
            x_next[i, s] = 0.0
        degree = 0.0
        for e in range(row_ptr[i], row_ptr[i + 1]):
            w = 1.0 * theta[theta_of[e]]
            degree += w
            j = senders[e]
            for s in range(n):
                x_next[i, s] += w * x_nb[j, s]
        for s in range(n):
            prev = r_out if s == 0 else x_cur[i, s - 1]
            cons = degree * x_cur[i, s] - x_next[i, s]
            # eq4-1: u^s = −ε Σ_j θ_ij a_ij (x̂_i^s − x̂_j^s) + α (x̂_i^{s−1} − x̂_i^s)
            x_next[i, s] = cons * -eps - alpha * x_cur[i, s] + alpha * prev
        # x_next[i] now holds u(m+τ); the branches below are per call, outside the stage loops
        if head < 0:
            for s in range(n):
                x[i, s] += x_next[i, s]
        else:
            for s in range(n):
                x[i, s] += buf[head, i, s]  # eq4-5: u(m) arrives
            if tau > 1:
                for s in range(n):
                    ahead[i, s] = ahead[i, s] - buf[nxt, i, s] + x_next[i, s]
            for s in range(n):
                buf[head, i, s] = x_next[i, s]  # u(m+τ) enters the line
        if use_pred:
            for s in range(n):  # eq4-2 with u(m+1), then eq4-3
                xh = x_hat1[i, s] + k_x * (x[i, s] - x_hat1[i, s]) + buf[nxt, i, s]
                x_hat1[i, s] = xh
                x_next[i, s] = xh + ahead[i, s]
        else:
            for s in range(n):
                x_next[i, s] = x[i, s]
