"""The agents of one pooled process, computed together (docs/scaling.md, "Pooled agents").

:class:`PoolCore` holds K agents as the rows of arrays and does their step as the numpy engine
of :mod:`dat_runtime.sim` does for a whole graph: the same equations in the same order (the
Kalman filter eq4-4, the predictors eq4-2 and eq4-3, the decision eq4-1, the plant eq4-5), the
same counter-based noise and drop draws (docs/design.md §3), so a pooled run is the simulator's
trial 0.  Each row uses only what its own neighbours delivered: the consensus term of row i sums
over i's links j → i, each weighted by w_ij(m) = θ_ij(m) · (j's message is in), where j's
prediction is a co-hosted row's (in this process, always in) or a remote neighbour's, as the
transport delivered it.  The fault shim's draws are made per directed link of the pool at once:
θ_ij(m) (eq3-2), the Gilbert–Elliott chains on top, and a neighbour latency of d steps (row i
decides with its own x̂_i(m) and x̂_j(m − d), none before step d), as
:class:`~dat_runtime.transport.shim.FaultShim` makes them for one agent.

Loads numpy only (no SciPy).  The sums over links are, for a small pool, one dense product with
the K × (K + R) weights of the delivered links; for a large one, the senders' rows gathered per
link and summed per receiver, whose cost grows with the links L rather than with K·(K + R)
(:data:`DENSE_PER_LINK`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import drops
from dat_runtime.core.algorithm import decide, predict_reference, predict_state
from dat_runtime.core.delay import DelayLine
from dat_runtime.core.kalman import kalman_step
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import ReferenceModel, input_table
from dat_runtime.transport.shim import BurstChannel, GilbertElliott

__all__ = ["DENSE_PER_LINK", "PoolCore"]

_CHUNK = 256  # steps of the input schedule tabulated at a time

DENSE_PER_LINK = 20
"""The dense product is used while K·(K + R) ≤ DENSE_PER_LINK · L: a weight of the dense product
costs about a twentieth of what a gathered link row costs (measured with numpy's OpenBLAS on one
thread, n = 10: the two cost the same near K = 330 at 16 links per agent)."""


class PoolCore:
    """K agents (``ids``) and their remote neighbours (``remote``, the senders of the pool's links
    that run elsewhere); step m is :meth:`predict` (rows of x̂(m+τ|m) to publish), then
    :meth:`decide_and_apply` with the remote predictions delivered."""

    def __init__(
        self,
        params: Params,
        ids: Sequence[int],
        seed: int,
        *,
        mode: Mode = Mode.FULL,
        latency: int = 0,
        burst: GilbertElliott | None = None,
        start: int = 0,
        dense: bool | None = None,
    ) -> None:
        self.ids = np.asarray(sorted(ids), dtype=np.int64)
        k = len(self.ids)
        if k == 0 or len(set(self.ids.tolist())) != k:
            raise ValueError("a pool needs distinct agent ids")
        self.params = params
        hosted = {int(i): r for r, i in enumerate(self.ids)}
        remote = sorted({j for i in self.ids for j, _ in params.neighbours(int(i))} - set(hosted))
        self.remote = tuple(remote)
        self._col = hosted | {j: k + c for c, j in enumerate(remote)}  # agent -> row of X
        # every directed link i <- j of the pool, sorted by (receiver row, sender id): the order a
        # single agent lists its neighbours in
        recv, send, prob = [], [], []
        for r, i in enumerate(self.ids.tolist()):
            for j, p in params.neighbours(i):
                recv.append(r)
                send.append(j)
                prob.append(p)
        self.link_receiver = np.asarray(recv, dtype=np.int64)  # row of the receiver
        self.link_sender = np.asarray(send, dtype=np.int64)  # agent id of the sender
        self._sender_col = np.asarray([self._col[j] for j in send], dtype=np.int64)
        self.link_remote = self._sender_col >= k  # the sender runs in another process
        self._remote_links = np.flatnonzero(self.link_remote)
        self._remote_source = self._sender_col[self._remote_links] - k  # index in ``remote``
        counts = np.bincount(self.link_receiver, minlength=k)
        links = len(recv)
        self.dense = k * (k + len(remote)) <= DENSE_PER_LINK * links if dense is None else dense
        # dense: W(m), w_ij(m) at [row of i, row of j]; else the senders' rows of every link and
        # where each receiver's links begin (the rows with links)
        self._weights = np.zeros((k, k + len(remote)) if self.dense else (0, 0))
        self._rows = np.zeros((0, 0) if self.dense else (links, params.stages))
        self._with_links = np.flatnonzero(counts)
        self._link_begin = (np.cumsum(counts) - counts)[self._with_links]
        self.degree = counts
        receivers = self.ids[self.link_receiver]
        self._keys = drops.link_keys(seed, 0, receivers, self.link_sender, params.drop_model)
        self._thresh = drops.threshold(np.asarray(prob, dtype=np.float64))
        self._burst = (
            BurstChannel(burst, seed, 0, receivers, self.link_sender, params.drop_model)
            if burst is not None
            else None
        )
        self._latency = int(latency)
        # the state of each row, as the simulator's _State for trial 0
        ix = self.ids
        self.use_kf = mode.uses_kalman
        self.use_pred = mode.uses_predictor and params.tau > 0
        self.h, self.phi, self.psi = params.h[ix], params.phi[ix], params.psi[ix]
        self.x = params.x0[ix].astype(np.float64).copy()
        self.x_hat1 = params.x_hat0[ix].astype(np.float64).copy()
        self.r_hat = params.r_hat0[ix].astype(np.float64).copy()
        self.p_kf = params.p0[ix].astype(np.float64).copy()
        self.r_pred1 = params.r_pred0[ix].astype(np.float64).copy()
        self.ref = ReferenceModel(
            seed, np.zeros(k, dtype=np.int64), ix, params.r0[ix], self.h, self.phi, self.psi
        )
        self.line = DelayLine(params.tau, self.x.shape) if params.tau > 0 else None
        self._inputs = [params.inputs[i] for i in ix.tolist()]
        self._v_tab = np.zeros((0, k))
        self._k_tab = 0
        n = params.stages
        # X: this step's predictions of the hosted rows, then the remote neighbours' (a ring of
        # d + 1 of them with a latency of d steps; step m − d's read by the consensus)
        self._ring = [np.zeros((k + len(remote), n)) for _ in range(self._latency + 1)]
        self._present = [np.zeros(len(remote), dtype=bool) for _ in range(self._latency + 1)]
        self.x_out = self._ring[0][:k]
        self.r_out = np.zeros(k)
        self.r_seen = np.zeros(k)  # r(m) of the last predict
        self.r_used = np.zeros(k)  # the estimate used at the last predict
        self.theta = np.ones(len(recv), dtype=bool)  # θ_ij(m) (with bursts) of the last step
        self.used = np.zeros(len(recv), dtype=bool)  # w_ij(m): θ and the message in
        self._u = np.zeros_like(self.x)
        self._step = start
        for m in range(start):  # the simulated world went on while these agents were down
            noise = self.ref.noise(m)
            self.ref.advance(m, self._v(m)[1], noise)

    @property
    def remote_index(self) -> dict[int, int]:
        """Remote neighbour id -> its index in :attr:`remote`."""
        k = len(self.ids)
        return {j: c - k for j, c in self._col.items() if c >= k}

    def _v(self, m: int) -> tuple[NDArray, NDArray, NDArray]:
        """(v(m−1), v(m), Σ_{l=1}^{τ−1} v(m+l)) of every row, as the simulator tabulates them."""
        tau = self.params.tau
        if m + tau >= self._k_tab + len(self._v_tab) or m - 1 < self._k_tab - 1:
            self._k_tab = max(m - 1, 0)
            self._v_tab = input_table(self._inputs, self._k_tab, m + _CHUNK + tau + 1)
        tab, k0 = self._v_tab, self._k_tab
        ahead = tab[m + 1 - k0 : m + tau - k0].sum(axis=0)
        return tab[max(m - 1, 0) - k0], tab[m - k0], ahead

    def prepare(self, m: int) -> None:
        """Make step m's predictor inputs now (their table's chunk from m on), so that step m's
        :meth:`predict` later costs what any step's does; the state is unchanged."""
        self._v(m)

    def predict(self, m: int) -> NDArray[np.float64]:
        """Step m, first half, every row: measure, filter and predict the reference (eq3-4, eq4-4,
        eq4-3), then the state (eq4-2, eq4-3); returns x̂(m+τ|m), shape (K, n) (a buffer of this
        core, valid until the next step).  ``r_seen``, ``r_used``: r(m) and the estimate used."""
        if m != self._step:
            raise ValueError(f"pool at step {self._step}, asked for step {m}")
        v_prev, v_now, v_ahead = self._v(m)
        noise = self.ref.noise(m)
        z = self.ref.measure(m, noise)
        if not self.use_kf:
            r_est = z / self.h
        elif m >= 1:
            self.r_hat, self.p_kf, _ = kalman_step(
                self.r_hat, self.p_kf, v_prev, z, self.phi, self.psi, self.h
            )  # eq4-4
            r_est = self.r_hat
        else:
            r_est = self.r_hat  # r̂(0): the configured initial estimate
        if self.use_pred:
            self.r_pred1 = predict_reference(self.r_pred1, r_est, v_now, self.params.k_r)
            self.r_out = self.r_pred1 + v_ahead  # eq4-3 for r̂(m+τ|m)
        else:
            self.r_out = r_est
        self.r_seen[:] = self.ref.r
        self.r_used[:] = r_est
        self.ref.advance(m, v_now, noise)  # eq3-4, used from step m + 1 on
        slot = self._ring[m % len(self._ring)]
        self.x_out = slot[: len(self.ids)]
        if self.use_pred:
            assert self.line is not None
            predict_state(self.x_hat1, self.x, self.line.applied, self.params.k_x, self.x_hat1)
            np.add(self.x_hat1, self.line.ahead_sum, out=self.x_out)  # eq4-3: x̂(m+τ|m)
        else:
            np.copyto(self.x_out, self.x)
        return self.x_out

    def decide_and_apply(
        self, m: int, remote: NDArray[np.float64], present: NDArray[np.bool_]
    ) -> None:
        """Step m, second half: ``remote`` (R, n) holds the remote neighbours' step-m predictions
        where ``present`` (R,) says they were delivered; decide u(m+τ) (eq4-1) with the links
        whose θ_ij(m) = 1 and whose message is in, apply u(m) (eq4-5)."""
        k = len(self.ids)
        slot = m % len(self._ring)
        self._ring[slot][k:] = remote
        self._present[slot][:] = present
        theta = drops.delivered_at(self._keys, self._thresh, m)
        if self._burst is not None:
            theta &= self._burst.advance(m)
        self.theta = theta
        stale = (m - self._latency) % len(self._ring)
        if m < self._latency:  # nothing published d steps before: no neighbour's value yet
            used = np.zeros_like(theta)
        else:
            used = theta.copy()
            used[self._remote_links] &= self._present[stale][self._remote_source]
        self.used = used
        # Σ_j w_ij (x̂_i − x̂_j) = d̃_i x̂_i − Σ_j w_ij x̂_j: a few numpy calls per step whatever
        # the number of links
        x_all = self._ring[stale]
        if self.dense:  # W(m): the pool's rows of the delivered links, [hosted rows, remote]
            weights = self._weights
            weights.fill(0.0)
            weights[self.link_receiver, self._sender_col] = used
            sums, delivered = weights @ x_all, weights.sum(axis=1)
        else:  # the sender's row of every link (the links are sorted by receiver), summed
            rows = self._rows
            np.take(x_all, self._sender_col, axis=0, out=rows)
            rows[~used] = 0.0
            sums = np.zeros_like(self.x_out)
            if len(rows):
                sums[self._with_links] = np.add.reduceat(rows, self._link_begin, axis=0)
            delivered = np.bincount(self.link_receiver, weights=used, minlength=k)
        cons = delivered[:, None] * self.x_out - sums
        p = self.params
        decide(self.x_out, self.r_out, cons, p.eps, p.alpha, out=self._u)
        if self.line is None:
            self.x += self._u
        else:
            self.x += self.line.applied  # eq4-5
            self.line.push(self._u)
        self._step = m + 1
