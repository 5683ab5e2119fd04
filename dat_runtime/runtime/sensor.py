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

import numpy as np

from dat_runtime.core import rng
from dat_runtime.core.network import agent_sensor
from dat_runtime.core.params import Params
from dat_runtime.core.reference import ScheduleCache

__all__ = ["SimulatedSensor", "ExternalSensor"]


class SimulatedSensor:
    """z_i(m) = h_i r_i(m) + ϑ_i(m) of the simulated reference; knows the true r_i(m).

    The reference model of :class:`~dat_runtime.core.reference.ReferenceModel` for one row, in
    Python floats: the same draws and the same operations in the same order (so the same values,
    bit for bit; a test holds them equal), without numpy's per-call cost on one-element arrays.
    """

    def __init__(self, params: Params, agent_id: int, seed: int) -> None:
        model = agent_sensor(params, agent_id, seed)
        key, sd_v, sd_w = model.noise_parameters()
        self._sd_v, self._sd_w = float(sd_v[0]), float(sd_w[0])
        one = key[:1]

        def normals(steps: np.ndarray) -> list[tuple[float, float]]:  # rng.normal_pair_int(key, m)
            twice = steps * np.uint64(2)
            first = rng.bits(one, twice).tolist()
            second = rng.bits(one, twice + np.uint64(1)).tolist()
            pair = rng.normal_pair_of_bits
            return [pair(b1, b2) for b1, b2 in zip(first, second, strict=True)]

        self._normals = rng.StepTable(normals)
        self._h = float(params.h[agent_id])
        self._r = float(model.r[0])
        self._v = ScheduleCache(params.inputs[agent_id])
        self._w = 0.0

    def prepare(self, m: int) -> None:
        """Make step m's draws and input now (their tables' chunk from m on), so that reading
        step m later costs what any step does; values and state are unchanged."""
        self._normals[m]
        self._v.value(m)

    def read(self, m: int) -> tuple[float | None, float]:
        """(z(m), r(m)): z(m) = h r(m) + ϑ(m)  (eq3-4)."""
        n_v, n_w = self._normals[m]
        self._w = n_w * self._sd_w
        return self._h * self._r + n_v * self._sd_v, self._r

    def advance(self, m: int) -> None:
        """r(m+1) = r(m) + v(m) + w(m)  (eq3-4)."""
        self._r = (self._r + self._v.value(m)) + self._w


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
