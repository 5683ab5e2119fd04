"""Telemetry: what an agent reports to the monitor each step (codec kind TELEMETRY).

The values of a step-m telemetry payload of agent i, for a run with n stages::

    index      field
    0 .. n-1   x_i^1(m) … x_i^n(m)   the plant's stage states before u(m) is applied
    n          r                      the true reference r_i(m) (NaN for an external sensor)
    n+1        r_hat                  the reference estimate used at step m (r̂_i(m), or z/h)
    n+2 …      received, injected_drops, lost, late, invalid
                                      cumulative link counters summed over i's neighbours

so ``count = n + 2 + 5``.  The monitor checks the count against n before using a payload.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dat_runtime.transport.base import LinkCounters

__all__ = ["COUNTERS", "size", "pack", "Telemetry", "unpack"]

COUNTERS = ("received", "injected_drops", "lost", "late", "invalid")


def size(stages: int) -> int:
    return stages + 2 + len(COUNTERS)


def pack(x: NDArray[np.float64], r: float, r_hat: float, counters: LinkCounters) -> NDArray:
    out = np.empty(size(len(x)))
    n = len(x)
    out[:n] = x
    out[n] = r
    out[n + 1] = r_hat
    out[n + 2 :] = [getattr(counters, c) for c in COUNTERS]
    return out


@dataclass(frozen=True)
class Telemetry:
    x: NDArray[np.float64]
    r: float
    r_hat: float
    counters: dict[str, int]


def unpack(values: NDArray[np.float64], stages: int) -> Telemetry:
    """Split a telemetry vector; raises ValueError if its length does not fit ``stages``."""
    if len(values) != size(stages):
        raise ValueError(f"telemetry has {len(values)} values, expected {size(stages)}")
    n = stages
    return Telemetry(
        x=np.array(values[:n]),
        r=float(values[n]),
        r_hat=float(values[n + 1]),
        counters={c: int(v) for c, v in zip(COUNTERS, values[n + 2 :], strict=True)},
    )
