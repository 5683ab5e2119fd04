"""Counter-based random draws: every draw is a pure function of (seed, trial, channel, ids, step).

docs/design.md §3: packet drops θ_ij(m) and noise draws w_i(k), ϑ_i(k) are not taken from a shared
sequential stream.  Each value is a hash of its coordinates, so an agent process, the in-process
network and the vectorised simulator compute the same θ and the same noise without talking.

The hash is the SplitMix64 finaliser (Steele, Lea & Flood, "Fast splittable pseudorandom number
generators", OOPSLA 2014) applied to ``key + step * GAMMA``, where ``key`` is itself a SplitMix64
chain over (seed, trial, channel, id...).  This is SplitMix64 run as a counter-based generator with
one stream per key.  Everything is vectorised over numpy ``uint64`` arrays (wrap-around arithmetic
is the intent).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Channel",
    "bits",
    "bits53",
    "normal_pair",
    "bits_int",
    "normal_pair_int",
    "normal_pair_of_bits",
    "StepTable",
    "stream_key",
    "uniform",
]

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_TWO_M53 = 2.0**-53


class Channel(enum.IntEnum):
    """Independent random channels.  The numbers are part of the reproducibility contract."""

    DROP_LINK = 1  # θ_ij(m), one draw per undirected link (per-link drop model)
    DROP_DIRECTION = 2  # θ_ij(m), one draw per receiver i and sender j (per-direction model)
    NOISE = 3  # the pair (ϑ_i(k), w_i(k)) of eq3-4
    BURST_STATE = 5  # Gilbert–Elliott channel state transitions (beyond the paper)


def _mix(z: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64 finaliser, in place on a fresh array (numpy scalars become 0-d arrays)."""
    z = np.asarray(z, dtype=np.uint64)
    t = np.empty_like(z)
    np.right_shift(z, _S30, out=t)
    z ^= t
    z *= _M1
    np.right_shift(z, _S27, out=t)
    z ^= t
    z *= _M2
    np.right_shift(z, _S31, out=t)
    z ^= t
    return z


def stream_key(seed: int, trial: ArrayLike, channel: int, *ids: ArrayLike) -> NDArray[np.uint64]:
    """Key of the stream for (seed, trial, channel, ids...), broadcast over array arguments."""
    with np.errstate(over="ignore"):
        key = _mix(np.asarray(seed, dtype=np.uint64) * _GAMMA + _GAMMA)
        for part in (trial, channel, *ids):
            key = _mix(
                np.asarray(key ^ (np.asarray(part, dtype=np.uint64) + np.uint64(1)) * _GAMMA)
            )
    return np.asarray(key, dtype=np.uint64)


def bits(key: NDArray[np.uint64], step: ArrayLike) -> NDArray[np.uint64]:
    """64 random bits for each key at ``step`` (broadcast)."""
    with np.errstate(over="ignore"):
        z = np.add(key, np.asarray(step, dtype=np.uint64) * _GAMMA, dtype=np.uint64)
        return _mix(z)


def bits53(key: NDArray[np.uint64], step: ArrayLike) -> NDArray[np.int64]:
    """The top 53 of the 64 bits, as int64 in [0, 2^53)."""
    b = bits(key, step)
    b >>= _S11
    return b.view(np.int64)


def uniform(key: NDArray[np.uint64], step: ArrayLike) -> NDArray[np.float64]:
    """Uniform draws in [0, 1) with 53 random bits: bits53 · 2^−53."""
    return bits53(key, step).astype(np.float64) * _TWO_M53


def normal_pair(
    key: NDArray[np.uint64], step: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two independent standard normals per key (Box–Muller on counters 2·step and 2·step + 1).

    With u1 = (bits53(2·step) + ½)·2^−53 ∈ (0, 1) and u2 = bits53(2·step + 1)·2^−53:
    ρ = √(−2 ln u1), returns (ρ cos 2πu2, ρ sin 2πu2).
    """
    step2 = np.asarray(step, dtype=np.uint64) * np.uint64(2)
    u1 = bits53(key, step2).astype(np.float64)
    u1 += 0.5
    u1 *= _TWO_M53
    angle = bits53(key, step2 + np.uint64(1)).astype(np.float64)
    angle *= 2.0 * np.pi * _TWO_M53
    rho = np.sqrt(-2.0 * np.log(u1))
    return rho * np.cos(angle), rho * np.sin(angle)


# -- one draw at a time, in Python integers -----------------------------------------------------
# For one row (the per-agent reference model): numpy's per-call overhead would dominate.  These
# are the same functions, bit for bit (integer arithmetic), and tests hold them equal.  An agent
# process takes its draws from a StepTable (below) instead: one vectorised call per chunk.

_MASK = (1 << 64) - 1
_G, _C1, _C2 = int(_GAMMA), int(_M1), int(_M2)


def bits_int(key: int, step: int) -> int:
    """:func:`bits` for one key and step, in Python integers."""
    z = (key + step * _G) & _MASK
    z = ((z ^ (z >> 30)) * _C1) & _MASK
    z = ((z ^ (z >> 27)) * _C2) & _MASK
    return z ^ (z >> 31)


def normal_pair_int(key: int, step: int) -> tuple[float, float]:
    """:func:`normal_pair` for one key and step (libm's log/cos/sin: equal to numpy's to an ulp)."""
    return normal_pair_of_bits(bits_int(key, 2 * step), bits_int(key, 2 * step + 1))


def normal_pair_of_bits(b1: int, b2: int) -> tuple[float, float]:
    """:func:`normal_pair_int` from its two draws ``b1 = bits(key, 2·step)`` and
    ``b2 = bits(key, 2·step + 1)`` (Python integers, e.g. a :class:`StepTable` of :func:`bits`)."""
    u1 = (float(b1 >> 11) + 0.5) * _TWO_M53
    angle = float(b2 >> 11) * (2.0 * math.pi * _TWO_M53)
    rho = math.sqrt(-2.0 * math.log(u1))
    return rho * math.cos(angle), rho * math.sin(angle)


Row = TypeVar("Row")


class StepTable(Generic[Row]):
    """Per-step values of a pure function of the step, made ``chunk`` steps at a time.

    ``make(steps)`` gets a uint64 array of consecutive steps and returns one row per step (a
    list).  An agent process needs a few draws per step: one vectorised call per chunk costs far
    less than numpy's (or Python's integer) per-call cost every step, and since every draw is a
    pure function of its step the values are the same in any order (moving back re-makes a chunk).
    """

    def __init__(self, make: Callable[[NDArray[np.uint64]], list[Row]], chunk: int = 1024) -> None:
        if chunk < 1:
            raise ValueError("a step table needs chunk >= 1")
        self._make = make
        self._chunk = chunk
        self._k0 = 0
        self._rows: list[Row] = []

    def __getitem__(self, step: int) -> Row:
        i = step - self._k0
        if not 0 <= i < len(self._rows):
            self._move(step)
            i = 0
        return self._rows[i]

    def _move(self, step: int) -> None:
        if step < 0:
            raise IndexError(f"step {step} < 0")
        self._k0 = step
        self._rows = self._make(np.arange(step, step + self._chunk, dtype=np.uint64))
