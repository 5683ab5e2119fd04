"""The agent loop: one agent's step, whatever carries its messages (docs/design.md §2, §4).

::

    for m in clock.steps(T):
        z, r = sensor.read(m)
        outgoing = core.predict(m, z)                    # eq4-4, eq4-2, eq4-3
        transport.publish(m, outgoing)
        ... record x(m), r(m), r̂(m); every K steps: transport.publish_telemetry(first step, ...)
        inbox = transport.collect(m, clock.deadline(m))  # delivered, dropped or lost, per neighbour
        core.decide_and_apply(m, inbox)                  # eq4-1, eq4-5

In lockstep, what an agent does between its neighbours' step-m messages and its own step-(m+1)
message (collect, decide, read, predict, publish) holds up every neighbour waiting for it.
Everything else (the telemetry record, its batches, the counters, the heartbeat) is done after
``publish``, while the neighbours' messages are on their way, so that path carries only the
algorithm.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

from dat_runtime.core.agent import AgentCore
from dat_runtime.runtime import telemetry
from dat_runtime.runtime.agent_journal import AgentJournal
from dat_runtime.runtime.clock import Clock
from dat_runtime.runtime.health import Heartbeat, NullHeartbeat
from dat_runtime.runtime.sensor import ExternalSensor, SimulatedSensor
from dat_runtime.transport.base import Inbox, LinkCounters, Transport, total

__all__ = ["AgentResult", "run_agent"]

NO_HEARTBEAT = NullHeartbeat()


@dataclass
class AgentResult:
    steps_done: int
    counters: LinkCounters
    overruns: int
    steps_per_s: float  # steady rate: from the end of the warm-up (a tenth, at most 100 steps)
    rss_warm_mb: float  # resident memory at the end of the warm-up (Linux; NaN elsewhere)
    start: int = 0  # the first step run (> 0 for a restarted agent that rejoined)
    cpu_us_per_step: float = float("nan")  # the main thread's CPU time per step, after warm-up
    # every thread of the process (Zenoh's receiving and sending threads too), after warm-up
    all_cpu_us_per_step: float = float("nan")


def run_agent(
    core: AgentCore,
    transport: Transport,
    clock: Clock,
    sensor: SimulatedSensor | ExternalSensor,
    steps: int,
    stop: threading.Event | None = None,
    telemetry_every: int = 1,
    heartbeat: Heartbeat | NullHeartbeat = NO_HEARTBEAT,
    start: int = 0,
    journal: AgentJournal | None = None,
) -> AgentResult:
    """Run steps ``start`` … ``steps − 1`` (or until ``stop`` is set); returns what was done.

    ``heartbeat`` is told, at each step, how many are done (it writes its file about once a
    second).

    Telemetry goes out in batches of ``telemetry_every`` steps; what is buffered is sent when the
    loop ends for any reason, so the monitor gets every step that was done.  ``journal``: each
    step m is appended to it as a one-step telemetry payload (its record, the counters up to m)
    once its decision is made, before the next prediction goes out, so a step done is on disk
    even if the process is then killed (:mod:`.agent_journal`).  ``start > 0``: a restarted agent
    rejoining the run with a fresh ``core`` (``sensor`` already at ``start``).
    """
    done = start
    warmup = start + min(100, (steps - start) // 10)
    rss_warm = float("nan")
    t_warm = time.perf_counter()
    cpu_warm, all_warm = time.thread_time(), time.process_time()
    batch = telemetry.Recorder(len(core.x), telemetry_every)
    batch.start(start)
    delivered = dict.fromkeys(transport.neighbours, 0)  # predictions the algorithm used, per j

    def send() -> None:
        c = transport.counters()
        links = [(delivered[j], c[j].injected_drops, c[j].lost) for j in transport.neighbours]
        transport.publish_telemetry(batch.first, batch.pack(total(c), links))

    order = transport.neighbours
    if journal is not None:  # one record, filled in place at every step
        size = telemetry.record_size(len(core.x)) + len(telemetry.COUNTERS)
        record = journal.writer(size + len(telemetry.LINK_COUNTERS) * len(order))
        last_into, values, write = batch.last_into, record.values, record.write

    def note(m: int, got: Inbox) -> None:  # step m's journal record: the inbox is not counted yet
        used = [delivered[j] + (got.get(j) is not None) for j in order]
        last_into(values, transport.counters_view(), used, order)  # written out at once
        write(m)

    def count(inbox: Inbox) -> None:
        for j, x_j in inbox.items():
            if x_j is not None:
                delivered[j] += 1

    # bound once: the loop body is the agent's whole step, and lookups are a part of its cost
    read, predict, advance = sensor.read, core.predict, sensor.advance
    publish, collect, decide = transport.publish, transport.collect, core.decide_and_apply
    deadline, add = clock.deadline, batch.add
    beat = heartbeat.step
    inbox: Inbox = {}  # the last step's, counted once the next prediction is out
    try:
        for m in clock.steps(steps, start):
            if stop is not None and stop.is_set():
                break
            if m == warmup:
                t_warm = time.perf_counter()
                cpu_warm, all_warm = time.thread_time(), time.process_time()
                rss_warm = rss_mb()
            z, r = read(m)
            publish(m, predict(m, z))  # eq4-4, eq4-2, eq4-3
            # the neighbours' step-m messages are on their way: the bookkeeping is done now
            count(inbox)
            inbox = {}
            beat(done)
            if len(batch) == telemetry_every:  # steps first … m − 1, counters up to m − 1
                send()
                batch.start(m)
            add(core.x, r, core.r_est)  # x(m): u(m) is not applied yet
            got = collect(m, deadline(m))
            decide(m, got)  # eq4-1, eq4-5
            if journal is not None:
                note(m, got)
            advance(m)
            done, inbox = m + 1, got  # counted once the step is done
    finally:
        count(inbox)
        batch.keep(done - batch.first)  # a step interrupted before its decision is not reported
        if len(batch):
            send()
    elapsed = time.perf_counter() - t_warm
    timed = done - warmup
    rate = timed / elapsed if timed > 0 and elapsed > 0 else float("nan")
    cpu, every = (
        per_step(time.thread_time() - cpu_warm, timed),
        per_step(time.process_time() - all_warm, timed),
    )
    return AgentResult(
        done - start, total(transport.counters()), clock.overruns, rate, rss_warm, start, cpu, every
    )


def per_step(seconds: float, steps: int) -> float:
    """CPU ``seconds`` over ``steps`` steps in µs per step (NaN for no steps)."""
    return 1e6 * seconds / steps if steps > 0 else float("nan")


def rss_mb() -> float:
    """Resident memory of this process in MB (Linux ``/proc``; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def memory_mb() -> tuple[float, float]:
    """(RSS, USS) of this process in MB (Linux): resident, and private to it (not shared)."""
    try:
        with open("/proc/self/smaps_rollup") as f:
            kb = {
                k.strip(): int(v.split()[0])
                for k, v in (line.split(":", 1) for line in f if line.strip().endswith("kB"))
            }
        return kb["Rss"] / 1024, (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024
    except (OSError, KeyError, ValueError):
        return float("nan"), float("nan")
