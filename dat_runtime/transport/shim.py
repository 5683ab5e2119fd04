"""Fault shim: wraps any Transport; the paper's input delay and packet drops live here.

docs/design.md §3.  Two kinds of channel pass through the shim, so the same agent code runs clean or
faulty:

- the **command channel** (decision → plant): ``command``, a τ-step delay line
  (:class:`~dat_runtime.core.delay.DelayLine`): a decision u(m+τ) pushed at step m reaches the
  plant at step m+τ (eq3-1).  The agent's predictor reads what is in flight from the same line
  (eq4-3 needs u(m+1) … u(m+τ−1): the controller knows what it has sent), so
  :class:`~dat_runtime.core.agent.AgentCore` is given this line instead of keeping its own.
- the **neighbour channels** (predictions between agents), below.

For receiver i and each neighbour j, the message handed to the agent at step m is
kept only if θ_ij(m) = 1 (eq3-2), with θ drawn counter-based by :mod:`dat_runtime.core.drops`
from (seed, trial, i, j, m) — so every process and the simulator see the same θ without talking.
The draw is made whether or not the inner transport delivered the message; ``injected_drops``
counts θ_ij(m) = 0 and is therefore a pure function of the seed, while ``lost`` / ``late`` /
``invalid`` stay what the inner (real) transport counted.  The shim counts its drops in the inner
transport's own counters of the link (:meth:`~dat_runtime.transport.base.Transport.counters_view`;
no transport counts ``injected_drops`` itself), so its counters are the inner transport's.

Two options go **beyond the paper** (both off by default):

- ``latency = d >= 0``: a message published at step m is handed to the agent at step m + d, so the
  agent decides with neighbours' predictions that are d steps stale.  θ is still drawn for the
  step m + d at which the message is used, so the random graph L̃(m) is the same as with d = 0;
  only the data are older.  For m < d nothing has been published yet: the entry is ``None``
  (a θ_ij(m) = 0 drawn for such a step is still counted in ``injected_drops``).  The paper's
  analysis (Theorem ``theor:conv``) does not cover d > 0.
- ``burst``: Gilbert–Elliott loss on top of θ.  Each link carries a two-state Markov chain
  (good/bad, starting good before step 0); at step m the state moves with probability
  ``p_good_to_bad`` / ``p_bad_to_good``, then the message is lost with probability ``loss_good`` or
  ``loss_bad`` of the new state.  Both uniforms are counter-based on ``Channel.BURST_STATE``, keyed
  like θ (one chain per undirected link for ``per-link``, per direction otherwise), so both ends of
  a link agree.  Burst losses are counted in ``injected_drops`` as well.

With p = 0, d = 0 and no burst the shim is the exact identity: ``collect`` returns the inner
transport's inbox object unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import drops, rng
from dat_runtime.core.delay import DelayLine
from dat_runtime.errors import ConfigError
from dat_runtime.transport.base import Inbox, LinkCounters, Transport

__all__ = ["GilbertElliott", "BurstChannel", "FaultShim"]

_MODEL_ID = {"per-link": 0, "per-direction": 1}


def _check_prob(name: str, p: float) -> float:
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"{name} must be a probability in [0, 1], got {p}")
    return p


@dataclass(frozen=True, slots=True)
class GilbertElliott:
    """Parameters of a Gilbert–Elliott bursty-loss channel (beyond the paper)."""

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            _check_prob(name, getattr(self, name))

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of steps in the bad state."""
        s = self.p_good_to_bad + self.p_bad_to_good
        return self.p_good_to_bad / s if s > 0 else 0.0

    @property
    def mean_loss(self) -> float:
        """Long-run loss rate of the chain alone."""
        b = self.stationary_bad
        return (1.0 - b) * self.loss_good + b * self.loss_bad


class BurstChannel:
    """Gilbert–Elliott state of a vector of links, advanced step by step (counter-based)."""

    def __init__(
        self,
        params: GilbertElliott,
        seed: int,
        trial: int,
        receiver: int | Sequence[int] | NDArray[np.int64],
        sender: int | Sequence[int] | NDArray[np.int64],
        model: drops.DropModel,
    ) -> None:
        if model not in _MODEL_ID:
            raise ConfigError(f"unknown drop model {model!r}")
        r = np.asarray(receiver, dtype=np.int64)
        s = np.asarray(sender, dtype=np.int64)
        r, s = np.broadcast_arrays(r, s)
        a, b = (np.minimum(r, s), np.maximum(r, s)) if model == "per-link" else (r, s)
        mid = _MODEL_ID[model]
        self.params = params
        self._k_move = rng.stream_key(seed, trial, rng.Channel.BURST_STATE, mid, a, b, 0)
        self._k_loss = rng.stream_key(seed, trial, rng.Channel.BURST_STATE, mid, a, b, 1)
        self.bad = np.zeros(r.shape, dtype=bool)  # state after the last advanced step
        self.step = -1  # last step advanced to

    def advance(self, step: int) -> NDArray[np.bool_]:
        """Move the chains through ``step`` (steps must not go backwards); True = message kept."""
        if step <= self.step:
            raise ConfigError(f"burst channel at step {self.step} cannot go back to {step}")
        p = self.params
        kept = np.ones(self.bad.shape, dtype=bool)
        for m in range(self.step + 1, step + 1):
            u = rng.uniform(self._k_move, m)
            self.bad = np.where(self.bad, u >= p.p_bad_to_good, u < p.p_good_to_bad)
            loss = np.where(self.bad, p.loss_bad, p.loss_good)
            kept = rng.uniform(self._k_loss, m) >= loss
        self.step = step
        return kept


class FaultShim:
    """A Transport that wraps another one and injects drops, latency and bursty loss."""

    def __init__(
        self,
        inner: Transport,
        *,
        seed: int,
        drop_prob: float | Mapping[int, float] = 0.0,
        model: drops.DropModel = "per-link",
        trial: int = 0,
        latency: int = 0,
        burst: GilbertElliott | None = None,
        tau: int = 0,
        stages: int = 1,
    ) -> None:
        """``tau``, ``stages``: the command channel's delay and the size of a decision (n);
        ``tau = 0`` is no command channel (``command`` is None: decisions apply at once)."""
        if model not in _MODEL_ID:
            raise ConfigError(f"unknown drop model {model!r}")
        if isinstance(latency, bool) or not isinstance(latency, int) or latency < 0:
            raise ConfigError(f"latency must be an integer number of steps >= 0, got {latency!r}")
        if isinstance(tau, bool) or not isinstance(tau, int) or tau < 0:
            raise ConfigError(f"tau must be an integer number of steps >= 0, got {tau!r}")
        # the paper's input delay (eq3-1): what the plant applies at m is what was sent at m − τ
        # (the agent keeps the sums it needs itself)
        self.command: DelayLine | None = (
            DelayLine(tau, (stages,), keep_sum=False) if tau > 0 else None
        )
        self._inner = inner
        self._agent = inner.agent
        self._neighbours = tuple(inner.neighbours)
        nb = np.asarray(self._neighbours, dtype=np.int64)
        if isinstance(drop_prob, Mapping):
            missing = [j for j in self._neighbours if j not in drop_prob]
            if missing:
                raise ConfigError(f"no drop probability for neighbours {missing}")
            p = [_check_prob(f"p[{self._agent},{j}]", drop_prob[j]) for j in self._neighbours]
        else:
            p = [_check_prob("drop probability", drop_prob)] * len(self._neighbours)
        self._p = np.asarray(p, dtype=np.float64)
        self._keys = drops.link_keys(seed, trial, self._agent, nb, model)
        # a few links per agent: θ of a chunk of steps at once (numpy's per-call cost would
        # dominate a per-step draw), one row of kept flags per step
        keys = np.atleast_1d(self._keys)[:, None]
        thresh = np.atleast_1d(drops.threshold(self._p))[:, None]
        self._kept = rng.StepTable(lambda steps: drops.delivered_at(keys, thresh, steps).T.tolist())
        self._latency = latency
        self._burst = (
            BurstChannel(burst, seed, trial, self._agent, nb, model) if burst is not None else None
        )
        self._held: dict[int, Inbox] = {}  # step -> inner inbox, while it waits out the latency
        # the inner transport's counters, where the drops are counted (taken at the first one)
        self._counted: Mapping[int, LinkCounters] | None = None
        self._identity = not self._p.any() and latency == 0 and burst is None

    @property
    def agent(self) -> int:
        """This agent's id."""
        return self._agent

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Neighbour ids, sorted."""
        return self._neighbours

    @property
    def inner(self) -> Transport:
        """The wrapped transport."""
        return self._inner

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Publish through the inner transport (faults apply on the receiving side)."""
        self._inner.publish(step, predicted)

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Telemetry passes through untouched."""
        self._inner.publish_telemetry(step, values)

    def theta(self, step: int) -> NDArray[np.bool_]:
        """θ_ij(step) for each neighbour j, in ``neighbours`` order (eq3-2; no burst, no state)."""
        return np.array(self._kept[step], dtype=bool)

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Inner inbox of step ``step - latency`` with θ_ij(step) = 0 entries set to None."""
        inbox = self._inner.collect(step, deadline)
        if self._identity:
            return inbox
        if self._latency:
            self._held[step] = inbox
            source = self._held.pop(step - self._latency, None)
            for s in [s for s in self._held if s < step - self._latency]:
                del self._held[s]
        else:
            source = inbox
        keep = self._kept[step]  # eq3-2: θ_ij(m) = 1 with probability 1 − p_ij, as theta()
        if self._burst is not None:
            keep = [k and b for k, b in zip(keep, self._burst.advance(step).tolist(), strict=True)]
        out: Inbox = {}
        for j, k in zip(self._neighbours, keep, strict=True):
            if not k:
                if self._counted is None:
                    self._counted = self._inner.counters_view()
                self._counted[j].injected_drops += 1
                out[j] = None
            else:
                out[j] = None if source is None else source.get(j)
        return out

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the inner transport's counters, which hold this shim's
        ``injected_drops``."""
        return self._inner.counters()

    def counters_view(self) -> Mapping[int, LinkCounters]:
        """The inner transport's counters themselves (:meth:`Transport.counters_view`)."""
        return self._inner.counters_view()

    def close(self) -> None:
        """Close the inner transport."""
        self._inner.close()

    def __enter__(self) -> FaultShim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
