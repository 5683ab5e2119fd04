"""N agent cores stepped in lockstep in one process: the reference loop for the networked runtime.

This is the per-agent path (filterpy inside, one :class:`AgentCore` per agent, θ_ij(m) drawn per
receiver and sender) that the vectorised simulator must reproduce exactly.  It is slow on purpose:
every agent does what an agent process does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import drops
from dat_runtime.core.agent import AgentCore
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import ReferenceModel

__all__ = ["Trace", "agent_sensor", "run_network"]


@dataclass
class Trace:
    """Per-step records of one trial: arrays of shape (T, N) (``stages``: (T, N, n) or None)."""

    x: NDArray[np.float64]  # x_i^n(k), the last stage
    r: NDArray[np.float64]  # r_i(k), the true reference
    r_hat: NDArray[np.float64]  # the reference estimate the agent used at step k
    stages: NDArray[np.float64] | None = None


def agent_sensor(params: Params, agent_id: int, seed: int, trial: int = 0) -> ReferenceModel:
    """The simulated reference of one agent (a batch of one row)."""
    i = np.array([agent_id])
    return ReferenceModel(
        seed, np.array([trial]), i, params.r0[i], params.h[i], params.phi[i], params.psi[i]
    )


def run_network(
    params: Params, steps: int, seed: int, mode: Mode = Mode.FULL, all_stages: bool = False
) -> Trace:
    """Run every agent's core for ``steps`` steps, trial 0 of ``seed``."""
    n_agents = params.n_agents
    agents = [AgentCore(params, i, mode) for i in range(n_agents)]
    sensors = [agent_sensor(params, i, seed) for i in range(n_agents)]
    links = [
        [(j, p, drops.link_keys(seed, 0, i, j, params.drop_model)) for j, p in params.neighbours(i)]
        for i in range(n_agents)
    ]
    trace = Trace(
        x=np.empty((steps, n_agents)),
        r=np.empty((steps, n_agents)),
        r_hat=np.empty((steps, n_agents)),
        stages=np.empty((steps, n_agents, params.stages)) if all_stages else None,
    )
    for m in range(steps):
        noise = [s.noise(m) for s in sensors]
        published = [
            a.predict(m, float(s.measure(m, nz)[0]))
            for a, s, nz in zip(agents, sensors, noise, strict=True)
        ]
        for i, a in enumerate(agents):
            trace.x[m, i] = a.x[-1]
            trace.r[m, i] = sensors[i].r[0]
            trace.r_hat[m, i] = a.r_est
            if trace.stages is not None:
                trace.stages[m, i] = a.x
        for i, a in enumerate(agents):
            inbox = {
                j: published[j] if drops.delivered(key, p, m) else None for j, p, key in links[i]
            }
            a.decide_and_apply(m, inbox)
        for i, s in enumerate(sensors):
            s.advance(m, params.inputs[i].values(np.array([m])), noise[i])
    return trace
