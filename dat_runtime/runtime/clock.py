"""Step clocks (docs/design.md §4).

- :class:`Lockstep`: step m+1 starts once step m's messages from every live neighbour were delivered
  or given up on; no deadlines.  The same seed gives the same run as the simulator.
- :class:`Realtime`: a fixed period from a common start epoch (wall clock, so processes on several
  machines agree).  Step m starts at ``epoch + m·period``; a neighbour's message not in by
  ``epoch + m·period + collect_fraction·period`` counts as a real drop.  An agent that falls behind
  starts the next step at once and counts the overrun.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

from dat_runtime.errors import ConfigError

__all__ = ["Clock", "Lockstep", "Realtime"]


class Clock:
    """Yields steps and, per step, the collect deadline (``time.monotonic()`` instant or None)."""

    overruns: int = 0

    def steps(self, count: int, start: int = 0) -> Iterator[int]:
        """Steps ``start`` … ``count − 1`` (a restarted agent rejoins at ``start``)."""
        raise NotImplementedError

    def deadline(self, m: int) -> float | None:
        raise NotImplementedError


class Lockstep(Clock):
    def steps(self, count: int, start: int = 0) -> Iterator[int]:
        return iter(range(start, count))

    def deadline(self, m: int) -> float | None:
        return None


class Realtime(Clock):
    def __init__(self, period_s: float, epoch: float, collect_fraction: float = 0.8) -> None:
        if not period_s > 0 or not math.isfinite(period_s):
            raise ConfigError(f"runtime.period_ms: must be finite and > 0, got {1000 * period_s:g}")
        if not 0 < collect_fraction <= 1:
            raise ConfigError(
                f"runtime.collect_fraction: must be in (0, 1], got {collect_fraction:g}"
            )
        self.period = period_s
        self.epoch = epoch  # time.time() seconds
        self.fraction = collect_fraction
        # translate the wall-clock epoch to the monotonic clock once
        self._mono_epoch = time.monotonic() + (epoch - time.time())
        self.overruns = 0

    def current(self) -> int:
        """The step the wall clock is in now (0 before the epoch)."""
        return max(0, math.floor((time.monotonic() - self._mono_epoch) / self.period))

    def steps(self, count: int, start: int = 0) -> Iterator[int]:
        for m in range(start, count):
            begin = self._mono_epoch + m * self.period
            wait = begin - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif m > start and -wait > self.period * self.fraction:
                self.overruns += 1
            yield m

    def deadline(self, m: int) -> float | None:
        return self._mono_epoch + (m + self.fraction) * self.period
