"""Bernoulli packet drops θ_ij(m) of eq3-2, drawn counter-based (docs/design.md §3).

θ_ij(m) = 1 means agent i receives agent j's step-m prediction; it is 0 with probability p_ij.

Two drop models, both with E[L̃] = L̄:

- ``per-link`` (default): one draw per undirected link {i, j} and step, seen by both ends — the
  paper's random undirected graph (Fig. 6-2).  Key: (seed, trial, DROP_LINK, min(i,j), max(i,j)).
- ``per-direction``: one draw per receiver i, sender j and step, as in real networks.
  Key: (seed, trial, DROP_DIRECTION, i, j).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dat_runtime.core import rng

DropModel = Literal["per-link", "per-direction"]

__all__ = ["DropModel", "delivered", "link_keys"]


def link_keys(
    seed: int, trial: ArrayLike, receiver: ArrayLike, sender: ArrayLike, model: DropModel
) -> NDArray[np.uint64]:
    """Stream keys of θ_{receiver,sender} (broadcast over array arguments)."""
    receiver = np.asarray(receiver, dtype=np.int64)
    sender = np.asarray(sender, dtype=np.int64)
    if model == "per-link":
        lo, hi = np.minimum(receiver, sender), np.maximum(receiver, sender)
        return rng.stream_key(seed, trial, rng.Channel.DROP_LINK, lo, hi)
    if model == "per-direction":
        return rng.stream_key(seed, trial, rng.Channel.DROP_DIRECTION, receiver, sender)
    raise ValueError(f"unknown drop model {model!r}")


def threshold(drop_prob: ArrayLike) -> NDArray[np.int64]:
    """⌈p · 2^53⌉: ``uniform ≥ p`` is exactly ``bits53 ≥ threshold`` (p · 2^53 is exact)."""
    return np.ceil(np.asarray(drop_prob, dtype=np.float64) * 2.0**53).astype(np.int64)


def delivered(keys: NDArray[np.uint64], drop_prob: ArrayLike, step: int) -> NDArray[np.bool_]:
    """θ(step) for each key: True with probability 1 − p (eq3-2), i.e. uniform(key, step) ≥ p."""
    return delivered_at(keys, threshold(drop_prob), step)


def delivered_at(keys: NDArray[np.uint64], thresh: NDArray[np.int64], step: ArrayLike) -> NDArray:
    """:func:`delivered` with the threshold precomputed by :func:`threshold` (``step`` broadcasts
    with ``keys``, e.g. a column of keys against a row of steps)."""
    return rng.bits53(keys, step) >= thresh
