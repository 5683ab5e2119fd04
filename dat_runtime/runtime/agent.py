"""The agent loop: one agent's step, whatever carries its messages (DESIGN §2, §4).

::

    for m in clock.steps(T):
        z, r = sensor.read(m)
        outgoing = core.predict(m, z)                    # eq4-4, eq4-2, eq4-3
        transport.publish(m, outgoing)
        inbox = transport.collect(m, clock.deadline(m))  # delivered, dropped or lost, per neighbour
        core.decide_and_apply(m, inbox)                  # eq4-1, eq4-5
        transport.publish_telemetry(m, ...)              # x(m), r(m), r̂(m), counters
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from dat_runtime.core.agent import AgentCore
from dat_runtime.runtime import telemetry
from dat_runtime.runtime.clock import Clock
from dat_runtime.runtime.sensor import ExternalSensor, SimulatedSensor
from dat_runtime.transport.base import LinkCounters, Transport, total

__all__ = ["AgentResult", "run_agent"]


@dataclass
class AgentResult:
    steps_done: int
    counters: LinkCounters
    overruns: int
    steps_per_s: float  # steady rate: from the end of the warm-up (a tenth, at most 100 steps)


def run_agent(
    core: AgentCore,
    transport: Transport,
    clock: Clock,
    sensor: SimulatedSensor | ExternalSensor,
    steps: int,
    stop: threading.Event | None = None,
) -> AgentResult:
    """Run ``steps`` steps (or until ``stop`` is set); returns what was done."""
    done = 0
    warmup = min(100, steps // 10)
    t_warm = time.perf_counter()
    for m in clock.steps(steps):
        if m == warmup:
            t_warm = time.perf_counter()
        if stop is not None and stop.is_set():
            break
        z, r = sensor.read(m)
        outgoing = core.predict(m, z)
        transport.publish(m, outgoing)
        inbox = transport.collect(m, clock.deadline(m))
        report = telemetry.pack(core.x, r, core.r_est, total(transport.counters()))
        core.decide_and_apply(m, inbox)
        sensor.advance(m)
        transport.publish_telemetry(m, report)
        done = m + 1
    elapsed = time.perf_counter() - t_warm
    rate = (done - warmup) / elapsed if done > warmup and elapsed > 0 else float("nan")
    return AgentResult(done, total(transport.counters()), clock.overruns, rate)
