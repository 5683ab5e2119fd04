"""The vectorised simulator: the core's equations over all agents and Monte Carlo trials at once.

State arrays have one row per (trial, agent) — row ``t·N + i`` — and one column per stage.  The
consensus term Σ_j θ_ij(m) a_ij (x̂_i − x̂_j) is one sparse product with the delivered Laplacian L̃(m):
each step keeps only the delivered directed links of every trial (θ = 1) in one block-diagonal CSR
matrix, so the work is proportional to the links that carry a packet, and no dense N×N matrix is
ever formed.

The per-step order and every equation are those of :class:`dat_runtime.core.agent.AgentCore`
(docs/design.md §2); the drop and noise draws are the same counter-based values
(docs/design.md §3), so trial 0 of a run equals the per-agent network with the same seed.

Beyond the paper, the simulator models what the fault shim can inject on top of θ
(:mod:`dat_runtime.transport.shim`, docs/beyond-the-paper.md) with the shim's own draws: a
neighbour latency of d steps (row i decides from its own x̂_i(m) and the delivered x̂_j(m − d),
none before step d) and Gilbert–Elliott bursts (a two-state chain per θ stream, keyed on
``Channel.BURST_STATE`` as the shim's, ANDed with θ).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from dat_runtime.core import drops, rng
from dat_runtime.core.algorithm import decide, predict_reference, predict_state
from dat_runtime.core.delay import DelayLine
from dat_runtime.core.kalman import kalman_step
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import ReferenceModel, input_table

__all__ = ["Engine", "SimResult", "link_deliveries", "numba_available", "simulate"]

Engine = Literal["auto", "numba", "numpy"]

_CHUNK = 256  # steps of the input schedule tabulated at a time
# The compiled engine splits the rows over the cores from this many stage entries (rows × n) on;
# below it, one thread.  A step of a small problem takes microseconds, less than handing work to
# another thread, and on a busy machine each step's wait for a descheduled worker can cost a
# whole scheduler time slice, so a small problem must never wait for a second thread.
_PARALLEL_FROM = 2048


@dataclass
class SimResult:
    """Records of every step: arrays (T, M, N); ``stages`` (T, M, N, n) when asked for."""

    x: NDArray[np.float64] | None  # x_i^n(k)
    r: NDArray[np.float64] | None  # r_i(k)
    r_hat: NDArray[np.float64] | None  # reference estimate used at step k
    stages: NDArray[np.float64] | None
    final_x: NDArray[np.float64]  # (M, N, n) x(T)
    final_r: NDArray[np.float64]  # (M, N) r(T), the true reference at the same step


def _stream_ends(params: Params) -> tuple[NDArray[np.int64], NDArray[np.int64], bool]:
    """The (receiver, sender) of each θ stream, and whether the model is per-link.

    Per-link: one stream per edge e (K = |E|), read by both directions.  Per-direction: stream e
    is edge e's receiver edges[e, 0] hearing edges[e, 1], stream |E| + e the reverse (K = 2|E|).
    """
    edges = params.edges
    if params.drop_model == "per-link":
        return edges[:, 0], edges[:, 1], True
    receivers = np.concatenate([edges[:, 0], edges[:, 1]])
    senders = np.concatenate([edges[:, 1], edges[:, 0]])
    return receivers, senders, False


def _drop_streams(
    params: Params, trials: int, seed: int, first_trial: int = 0
) -> tuple[NDArray, NDArray, bool]:
    """The θ streams of trials ``first_trial …``, shape (trials, K), and their thresholds (K,);
    the third value says whether the model is per-link (see :func:`_stream_ends`)."""
    tt = np.arange(first_trial, first_trial + trials)[:, None]
    receivers, senders, per_link = _stream_ends(params)
    keys = drops.link_keys(seed, tt, receivers[None, :], senders[None, :], params.drop_model)
    p = params.drop_prob if per_link else np.concatenate([params.drop_prob] * 2)
    return keys, drops.threshold(p), per_link


def _burst_streams(
    params: Params, trials: int, seed: int, first_trial: int = 0
) -> tuple[NDArray[np.uint64], NDArray[np.uint64]]:
    """Keys of the Gilbert–Elliott chains of every θ stream, shape (trials, K) each: the state
    move and the loss draw, keyed as the fault shim's ``BurstChannel`` (one chain per undirected
    link per-link, per direction otherwise), so both see the same chain."""
    tt = np.arange(first_trial, first_trial + trials)[:, None]
    receivers, senders, per_link = _stream_ends(params)
    model_id = 0 if per_link else 1
    a, b = receivers[None, :], senders[None, :]  # per-link: edges have i < j, i.e. (min, max)
    ch = rng.Channel.BURST_STATE
    return (
        rng.stream_key(seed, tt, ch, model_id, a, b, 0),
        rng.stream_key(seed, tt, ch, model_id, a, b, 1),
    )


class _Bursts:
    """The Gilbert–Elliott state of every θ stream, advanced one step at a time (numpy engine);
    the rule of the shim's ``BurstChannel.advance``: move the state, then draw the loss."""

    def __init__(self, params: Params, trials: int, seed: int, first_trial: int) -> None:
        assert params.burst is not None
        k_move, k_loss = _burst_streams(params, trials, seed, first_trial)
        self.k_move, self.k_loss = k_move.ravel(), k_loss.ravel()
        self.p_gb, self.p_bg, self.loss_good, self.loss_bad = params.burst
        self.bad = np.zeros(self.k_move.shape, dtype=bool)  # good before step 0

    def kept(self, m: int) -> NDArray[np.bool_]:
        """Move every chain to step m; True where the burst channel keeps the message."""
        u = rng.uniform(self.k_move, m)
        self.bad = np.where(self.bad, u >= self.p_bg, u < self.p_gb)
        loss = np.where(self.bad, self.loss_bad, self.loss_good)
        return rng.uniform(self.k_loss, m) >= loss


def link_deliveries(params: Params, steps: int, seed: int, trial: int = 0) -> NDArray[np.bool_]:
    """θ of every directed link at steps 0 … steps − 1 of ``trial``: (steps, 2|E|), column e is
    edge e's receiver edges[e, 0] hearing edges[e, 1], column |E| + e the reverse.  The draws the
    simulator and the fault shim make (with the burst channel, without the latency's first steps,
    which are not drops)."""
    keys, thresh, per_link = _drop_streams(params, 1, seed, trial)
    keys = keys.ravel()
    bursts = _Bursts(params, 1, seed, trial) if params.burst is not None else None
    out = np.empty((steps, 2 * len(params.edges)), dtype=bool)
    for m in range(steps):
        theta = drops.delivered_at(keys, thresh, m)
        if bursts is not None:
            theta &= bursts.kept(m)
        out[m] = np.concatenate([theta, theta]) if per_link else theta
    return out


class _DeliveredLaplacian:
    """L̃(m): the block-diagonal Laplacian of the delivered directed links of every trial.

    Row t·N + i holds d̃_i(m) = Σ_j θ_ij(m) a_ij on the diagonal and −θ_ij(m) a_ij off it, so
    L̃(m) x̂ = Σ_j θ_ij a_ij (x̂_i − x̂_j) in one sparse product.  Only delivered links are stored.
    """

    def __init__(self, params: Params, trials: int, seed: int, first_trial: int = 0) -> None:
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
        self._keys, self._thresh, per_link = _drop_streams(params, trials, seed, first_trial)
        self._latency = params.latency
        self._bursts = (
            _Bursts(params, trials, seed, first_trial) if params.burst is not None else None
        )
        # both directions of a link share one draw per-link: entry (t, i <- j) reads edge {i, j}
        source, per_trial = (edge, n_edges) if per_link else (direction, 2 * n_edges)
        # where each stored entry reads its θ; diagonal slots read a constant True at the end
        take = source[None, :] + (t * per_trial)[:, None]
        take[:, ~is_off] = trials * per_trial
        self._take = take.ravel()
        self._minus_ones = np.full(trials * width, -1.0)

    def at(self, m: int) -> sp.csr_matrix:
        """L̃(m) for step m: a pure function of m without bursts; with them, the steps must be
        taken in order (the chains move one step per call)."""
        theta = drops.delivered_at(self._keys, self._thresh, m).ravel()
        if self._bursts is not None:
            theta &= self._bursts.kept(m)
        if m < self._latency:  # nothing published d steps before: no neighbour's value yet
            theta[:] = False
        mask = np.take(np.append(theta, True), self._take)
        indices = np.compress(mask, self._indices)
        counts = np.add.reduceat(mask.view(np.uint8), self._row_start, dtype=self._idx)
        indptr = np.zeros(counts.size + 1, dtype=self._idx)
        np.cumsum(counts, out=indptr[1:])
        data = self._minus_ones[: indices.size].copy()
        data[indptr[:-1]] = counts - 1  # the diagonal slot: d̃_i = delivered senders of row i
        return sp.csr_matrix((data, indices, indptr), shape=self._shape)


class _State:
    """What every engine starts from: the per-row arrays of the configured initial conditions."""

    def __init__(
        self, params: Params, trials: int, seed: int, mode: Mode, first_trial: int = 0
    ) -> None:
        n_agents = params.n_agents
        self.trials, self.n_agents = trials, n_agents
        self.use_kf = mode.uses_kalman
        self.use_pred = mode.uses_predictor and params.tau > 0
        trial_of = np.repeat(np.arange(first_trial, first_trial + trials), n_agents)
        agent_of = np.tile(np.arange(n_agents), trials)

        def per_row(a: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.tile(np.asarray(a, dtype=np.float64), (trials,) + (1,) * (np.ndim(a) - 1))

        self.h, self.phi, self.psi = per_row(params.h), per_row(params.phi), per_row(params.psi)
        self.x = per_row(params.x0)
        self.x_hat1 = per_row(params.x_hat0)
        self.r_hat, self.p_kf = per_row(params.r_hat0), per_row(params.p0)
        self.r_pred1 = per_row(params.r_pred0)
        self.ref = ReferenceModel(seed, trial_of, agent_of, per_row(params.r0), self.h, self.phi,
                                  self.psi)  # fmt: skip


class _NumpyEngine:
    """The step in numpy array operations, one pass over the arrays each.

    The draws are pure functions of the step (docs/design.md §3), so a second thread prepares
    step m+1's delivered links L̃(m+1) and noise while this one computes step m (numpy releases
    the GIL).
    """

    def __init__(
        self, params: Params, trials: int, seed: int, st: _State, first_trial: int = 0
    ) -> None:
        self.params, self.st = params, st
        self.line = DelayLine(params.tau, st.x.shape) if params.tau > 0 else None
        self.laplacian = _DeliveredLaplacian(params, trials, seed, first_trial)
        self.x_out = np.empty_like(st.x)
        # latency d: the predictions of the last d + 1 steps, oldest first (step m − d's in front)
        self.history = [np.zeros_like(st.x) for _ in range(params.latency + 1)]
        self.u_new = np.empty_like(st.x)
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.upcoming = self.pool.submit(self._draws, 0)
        self.r_out = None

    def _draws(self, m: int) -> tuple[sp.csr_matrix, tuple[NDArray, NDArray]]:
        return self.laplacian.at(m), self.st.ref.noise(m)

    def reference(self, m: int, inputs: tuple[NDArray, NDArray, NDArray], r_seen: NDArray,
                  r_used: NDArray) -> None:  # fmt: skip
        """Measure, filter and predict the reference of step m.

        ``inputs`` = (v(m−1), v(m), Σ_{l=1}^{τ−1} v(m+l)); writes r(m) into ``r_seen`` and the
        estimate used at m into ``r_used``.
        """
        st, p = self.st, self.params
        v_prev, v_now, v_ahead = inputs
        self.lap, self.noise = self.upcoming.result()
        self.upcoming = self.pool.submit(self._draws, m + 1)
        z = st.ref.measure(m, self.noise)
        if not st.use_kf:
            r_est = z / st.h
        elif m >= 1:
            st.r_hat, st.p_kf, _ = kalman_step(st.r_hat, st.p_kf, v_prev, z, st.phi, st.psi, st.h)
            r_est = st.r_hat  # eq4-4
        else:
            r_est = st.r_hat  # r̂(0): the configured initial estimate
        if st.use_pred:
            st.r_pred1 = predict_reference(st.r_pred1, r_est, v_now, p.k_r)
            self.r_out = st.r_pred1 + v_ahead  # eq4-3 for r̂(m+τ|m)
        else:
            self.r_out = r_est
        r_seen[:] = st.ref.r
        r_used[:] = r_est
        st.ref.advance(m, v_now, self.noise)  # eq3-4, used from step m + 1 on

    def consensus(self, m: int) -> None:
        """Predict (eq4-2, eq4-3), decide (eq4-1) and move the plant to step m + 1 (eq4-5)."""
        st, p, line = self.st, self.params, self.line
        if st.use_pred:
            predict_state(st.x_hat1, st.x, line.applied, p.k_x, out=st.x_hat1)  # eq4-2
            np.add(st.x_hat1, line.ahead_sum, out=self.x_out)  # eq4-3: x̂(m+τ|m)
        else:
            np.copyto(self.x_out, st.x)
        if p.latency == 0:
            cons = self.lap @ self.x_out  # Σ_j θ_ij a_ij (x̂_i − x̂_j)
        else:
            # Σ_j θ_ij a_ij (x̂_i(m) − x̂_j(m − d)) = L̃ x̂(m − d) + d̃_i (x̂_i(m) − x̂_i(m − d)),
            # d̃_i the delivered degree (each row's diagonal slot is stored first)
            newest = self.history.pop(0)
            np.copyto(newest, self.x_out)
            self.history.append(newest)
            stale = self.history[0]
            degree = self.lap.data[self.lap.indptr[:-1]]
            cons = self.lap @ stale
            cons += degree[:, None] * (self.x_out - stale)
        decide(self.x_out, self.r_out, cons, p.eps, p.alpha, out=self.u_new)
        if line is None:
            st.x += self.u_new
        else:
            st.x += line.applied  # eq4-5
            line.push(self.u_new)

    def close(self) -> None:
        self.upcoming.cancel()
        self.pool.shutdown()


class _NumbaEngine:
    """The same step compiled (:mod:`dat_runtime.kernel`): θ(m) drawn, then one pass over the rows
    doing the reference side, the consensus, the plant and the next step's predictor."""

    def __init__(
        self, params: Params, trials: int, seed: int, st: _State, first_trial: int = 0
    ) -> None:
        import numba

        from dat_runtime import kernel

        self.kernel, self.params, self.st = kernel, params, st
        self.numba = numba
        self.threads = 1 if st.x.size < _PARALLEL_FROM else numba.get_num_threads()
        n_agents, edges = params.n_agents, params.edges
        n_edges = len(edges)
        e_idx = np.arange(n_edges)
        receivers = np.concatenate([edges[:, 0], edges[:, 1]])
        senders = np.concatenate([edges[:, 1], edges[:, 0]])
        tt = np.arange(trials)[:, None]
        # as _DeliveredLaplacian's
        keys, thresh, per_link = _drop_streams(params, trials, seed, first_trial)
        if per_link:
            source, per_trial = np.concatenate([e_idx, e_idx]), n_edges
        else:
            source, per_trial = np.arange(2 * n_edges), 2 * n_edges
        order = np.lexsort((senders, receivers))
        receivers, senders, source = receivers[order], senders[order], source[order]
        self.senders = (senders[None, :] + tt * n_agents).ravel()
        self.theta_of = (source[None, :] + tt * per_trial).ravel()
        counts = np.tile(np.bincount(receivers, minlength=n_agents), trials)
        self.row_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.keys = np.ascontiguousarray(keys.ravel())
        self.thresh = np.tile(np.broadcast_to(thresh, (per_trial,)), trials).astype(np.int64)
        self.theta = np.empty(self.keys.size, dtype=np.bool_)
        self.links = (self.row_ptr, self.senders, self.theta_of)
        self.bursts = None
        if params.burst is not None:
            k_move, k_loss = _burst_streams(params, trials, seed, first_trial)
            self.bursts = (
                np.ascontiguousarray(k_move.ravel()),
                np.ascontiguousarray(k_loss.ravel()),
                np.zeros(self.keys.size, dtype=np.bool_),  # the chains' states: good at first
                np.asarray(params.burst, dtype=np.float64),
            )
        self.noise_key, sd_v, sd_w = st.ref.noise_parameters()
        self.model = (st.h, st.phi, st.psi, sd_v, sd_w)
        self.r_out = np.empty(st.x.shape[0])
        tau = params.tau
        self.buf = np.zeros((max(tau, 1), *st.x.shape))  # the delay line, u(m) in slot head
        self.ahead = np.zeros(st.x.shape)
        self.head = 0 if tau > 0 else -1
        # the predictions of steps m − d … m + 1 in a ring (step k's in slot k mod (d + 2)):
        # step m reads its own of m and its neighbours' of m − d, and writes m + 1's
        self.latency = params.latency
        self.hist = np.zeros((self.latency + 2, *st.x.shape))
        x_cur = self.hist[0]
        if st.use_pred:  # step 0's predictions; later steps' come out of the fused pass
            previous = self._use_threads()
            try:
                kernel.predict_rows(st.x, st.x_hat1, self.buf[0], self.ahead, params.k_x, x_cur)
            finally:
                numba.set_num_threads(previous)
        else:
            np.copyto(x_cur, st.x)

    def reference(self, m: int, inputs: tuple[NDArray, NDArray, NDArray], r_seen: NDArray,
                  r_used: NDArray) -> None:  # fmt: skip
        """Keep step m's inputs and outputs: the compiled pass does the reference side per row."""
        self.inputs, self.seen = inputs, (r_seen, r_used, self.r_out)

    def _use_threads(self) -> int:
        """Set this thread's numba thread count to the engine's; returns the one it replaces
        (restored after each call: the count is the calling thread's, and may be the user's)."""
        previous = self.numba.get_num_threads()
        self.numba.set_num_threads(self.threads)
        return previous

    def consensus(self, m: int) -> None:
        p, st = self.params, self.st
        slots = len(self.hist)
        x_cur, x_next = self.hist[m % slots], self.hist[(m + 1) % slots]
        x_nb = self.hist[(m - self.latency) % slots]
        previous = self._use_threads()
        try:
            self.kernel.delivered(self.keys, self.thresh, m, self.theta)
            if self.bursts is not None:
                self.kernel.burst_keep(*self.bursts, m, self.theta)
            if m < self.latency:  # nothing published d steps before: no neighbour's value yet
                self.theta[:] = False
            self.kernel.step_rows(
                m, self.links, self.theta, (p.eps, p.alpha, p.k_x, p.k_r), (st.use_kf, st.use_pred),
                self.noise_key, self.model, (st.ref.r, st.r_hat, st.p_kf, st.r_pred1), self.inputs,
                self.seen, (st.x, st.x_hat1, self.buf, self.ahead,
                self.head), x_cur, x_nb, x_next,
            )  # fmt: skip
        finally:
            self.numba.set_num_threads(previous)
        if self.head >= 0:
            self.head = (self.head + 1) % len(self.buf)

    def close(self) -> None:
        pass


def numba_available() -> bool:
    """True when the compiled engine can be used (numba imports)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def simulate(
    params: Params,
    *,
    trials: int,
    steps: int,
    seed: int,
    mode: Mode = Mode.FULL,
    record: bool = True,
    all_stages: bool = False,
    engine: Engine = "auto",
    progress: Callable[[int], None] | None = None,
    first_trial: int = 0,
) -> SimResult:
    """Run M = ``trials`` Monte Carlo trials of the algorithm for T = ``steps`` steps.

    ``engine``: ``numba`` (compiled, fused passes over the rows), ``numpy`` (array operations) or
    ``auto`` (numba when it imports).  Both compute the same equations in the same order, with the
    same counter-based draws; they agree to rounding.

    The trials are those numbered ``first_trial`` … ``first_trial + trials − 1``: every draw is a
    pure function of its trial's number and each trial's rows are computed on their own, so trials
    split over several calls give the same values, bit for bit, as one call.
    """
    if first_trial < 0:
        raise ValueError(f"first_trial must be >= 0, got {first_trial}")
    if engine == "auto":
        engine = "numba" if numba_available() else "numpy"
    if engine not in ("numba", "numpy"):
        raise ValueError(f"unknown engine {engine!r} (numba, numpy or auto)")
    n_agents, n, tau = params.n_agents, params.stages, params.tau
    rows = trials * n_agents
    st = _State(params, trials, seed, mode, first_trial)
    engine_class = _NumbaEngine if engine == "numba" else _NumpyEngine
    eng = engine_class(params, trials, seed, st, first_trial)

    rec_x = np.empty((steps, rows)) if record else None
    rec_r = np.empty((steps, rows)) if record else None
    rec_rh = np.empty((steps, rows)) if record else None
    rec_st = np.empty((steps, rows, n)) if record and all_stages else None
    r_seen, r_used = np.empty(rows), np.empty(rows)  # when not recorded

    report_every = max(1, steps // 100)
    v_tab = np.zeros((0, n_agents))
    k_tab = 0
    per_row = engine == "numpy"  # the compiled kernel reads inputs per agent (row mod N)
    try:
        for m in range(steps):
            if m + tau >= k_tab + len(v_tab):  # tabulate v(k) for k in [m − 1, m + CHUNK + τ)
                k_tab = max(m - 1, 0)
                v_tab = input_table(list(params.inputs), k_tab, m + _CHUNK + tau + 1)
            v_prev, v_now = v_tab[max(m - 1, 0) - k_tab], v_tab[m - k_tab]
            v_ahead = v_tab[m + 1 - k_tab : m + tau - k_tab].sum(axis=0)  # Σ_{l=1}^{τ−1} v(m+l)
            if per_row:
                v_prev, v_now, v_ahead = (np.tile(a, trials) for a in (v_prev, v_now, v_ahead))
            if record:
                rec_x[m] = st.x[:, -1]
                if rec_st is not None:
                    rec_st[m] = st.x
            eng.reference(m, (v_prev, v_now, v_ahead), rec_r[m] if record else r_seen,
                          rec_rh[m] if record else r_used)  # fmt: skip
            eng.consensus(m)
            if progress is not None and (m + 1) % report_every == 0:
                progress(m + 1)
    finally:
        eng.close()

    def shaped(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        return None if a is None else a.reshape(steps, trials, n_agents, *a.shape[2:])

    return SimResult(
        x=shaped(rec_x),
        r=shaped(rec_r),
        r_hat=shaped(rec_rh),
        stages=shaped(rec_st),
        final_x=st.x.reshape(trials, n_agents, n),
        final_r=st.ref.r.reshape(trials, n_agents).copy(),
    )
