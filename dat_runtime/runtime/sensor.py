"""Where an agent's measurement z_i(m) comes from.

- :class:`SimulatedSensor`: the paper's reference model (eq3-4), counter-based noise, so a run is
  reproducible and equals the simulator's trial 0.
- :class:`ExternalSensor`: measurements published by any program on the agent's measurement key
  (``dat/<run>/agent/<i>/measurement``, codec kind MEASUREMENT, one value).  The agent uses the
  newest measurement that arrived since its last step; with none new, its Kalman filter only
  predicts (no update).
"""

from __future__ import annotations

import math

from dat_runtime.core.network import agent_sensor
from dat_runtime.core.params import Params
from dat_runtime.core.reference import ScheduleCache

__all__ = ["SimulatedSensor", "ExternalSensor"]


class SimulatedSensor:
    """z_i(m) = h_i r_i(m) + ϑ_i(m) of the simulated reference; knows the true r_i(m)."""

    def __init__(self, params: Params, agent_id: int, seed: int) -> None:
        self._model = agent_sensor(params, agent_id, seed)
        self._v = ScheduleCache(params.inputs[agent_id])
        self._noise: tuple | None = None

    def read(self, m: int) -> tuple[float | None, float]:
        """(z(m), r(m))."""
        self._noise = self._model.noise(m)
        return float(self._model.measure(m, self._noise)[0]), float(self._model.r[0])

    def advance(self, m: int) -> None:
        self._model.advance(m, self._v.value(m), self._noise)


class ExternalSensor:
    """The newest externally published z_i; the true reference is unknown (NaN).

    The step field of a measurement is the sensor's own sequence number: at each agent step the
    newest measurement that arrived since the last step is used, and one whose number is not above
    the last used (a duplicate or out of order) is counted as stale and ignored.
    """

    def __init__(self) -> None:
        self._newest: tuple[int, float] | None = None
        self._last_used = -1
        self.received = 0
        self.stale = 0

    def offer(self, seq: int, z: float) -> None:
        """Called by the transport when a measurement arrives."""
        if seq <= self._last_used or (self._newest is not None and seq <= self._newest[0]):
            self.stale += 1
            return
        self._newest = (seq, z)
        self.received += 1

    def read(self, m: int) -> tuple[float | None, float]:
        if self._newest is None:
            return None, math.nan
        seq, z = self._newest
        self._newest = None
        self._last_used = seq
        return z, math.nan

    def advance(self, m: int) -> None:
        pass
