"""A pooled agent process: the agents of ``dat-runtime agent --ids 0-249`` on one Zenoh session,
computed together (docs/scaling.md, "Pooled agents").

:func:`pool_main` is :func:`~dat_runtime.runtime.agent_process.agent_main` for several agents:
the same start (neighbours, monitor, the launcher's ``GO``, or a rejoin), the same end (the
monitor's receipt of every agent's telemetry).  Per step m (:func:`run_pool`)::

    x̂ = core.predict(m)                      # every hosted row: eq4-4, eq4-2, eq4-3
    transport.publish_all(m, x̂)              # one payload per agent, on its own key
    ... the telemetry records and batches, per agent
    transport.collect_into(m, remote, in)    # the remote neighbours' step-m messages
    core.decide_and_apply(m, remote, in)     # θ per link (the shim's draws), eq4-1, eq4-5

Co-hosted agents' messages are taken from memory (:mod:`dat_runtime.transport.pooled`).  Each
hosted agent sends its own telemetry batches with its own link counters, exactly as a single
agent's (:mod:`dat_runtime.runtime.telemetry`).
"""

from __future__ import annotations

import math
import time
from functools import partial

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from dat_runtime.errors import ConfigError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.agent import AgentResult, per_step, rss_mb
from dat_runtime.runtime.agent_process import (
    AgentPlan,
    open_transport,
    wait_for_the_monitor,
    wait_to_start,
)
from dat_runtime.runtime.clock import Clock, Realtime
from dat_runtime.runtime.health import Heartbeat, NullHeartbeat, open_heartbeat
from dat_runtime.runtime.pool_core import PoolCore
from dat_runtime.runtime.telemetry import COUNTERS
from dat_runtime.transport import keys
from dat_runtime.transport.base import LinkCounters
from dat_runtime.transport.ids import span
from dat_runtime.transport.pooled import PooledTransport
from dat_runtime.transport.shim import GilbertElliott

__all__ = ["TELEMETRY_RATE", "pool_main", "run_pool", "telemetry_batch"]

TELEMETRY_RATE = 250.0
"""The most telemetry messages a realtime pooled process sends per second (one per agent per
batch: :func:`telemetry_batch`)."""


def telemetry_batch(every: int, agents: int, clock: str, period_ms: float) -> int:
    """Steps per telemetry batch of a pool of ``agents``: ``runtime.telemetry_every`` (``every``),
    lengthened in realtime to the fewest steps that keep the pool under :data:`TELEMETRY_RATE`
    messages per second, since each of its agents sends one message per batch (a telemetry
    message costs about as much CPU, in the pool's and the monitor's Zenoh threads, whatever
    its length)."""
    if clock != "realtime":
        return every
    return max(every, math.ceil(1000.0 * agents / (period_ms * TELEMETRY_RATE)))


def pool_main(plan: AgentPlan) -> AgentResult:
    """Run the agents ``plan.agent_ids`` to the end of the run; returns what they did together
    (steps, counters summed over every link of the pool).  With ``plan.announce`` the last line is
    ``RESULT <json>``: the pool's first agent as ``agent``, its ids as ``agents``, and ``links``
    per sender j summed over j's hosted receivers."""
    rt, params, ids = plan.spec, plan.params, tuple(sorted(plan.agent_ids))
    bad = [i for i in ids if not 0 <= i < params.n_agents]
    if bad:
        raise ConfigError(
            f"--ids: agents {span(bad)} are not in the graph (agents 0..{params.n_agents - 1})"
        )
    if rt.sensor == "external":
        raise ConfigError("runtime.sensor = 'external' needs one agent per process (--id)")
    keys.validate_run(rt.run)
    # the pool's product over its links (PoolCore.decide_and_apply) runs on this thread alone:
    # OpenBLAS splits a product of several hundred rows over a thread per core and keeps those
    # threads spinning between steps, on the cores the other processes of the run share
    threadpool_limits(1, user_api="blas")
    hb = open_heartbeat(
        plan.heartbeat,
        plan.heartbeat_s,
        role="agent",
        ident=ids[0],
        steps=rt.steps,
        step_bound_s=rt.step_bound_s,
    )
    hb.waiting(rt.ready_timeout_s, "the Zenoh session")
    who = f"agents {span(ids)}"
    every = telemetry_batch(rt.telemetry_every, len(ids), rt.clock, rt.period_ms)
    transport = open_transport(
        plan,
        who,
        partial(
            PooledTransport,
            agents=ids,
            neighbours={i: [j for j, _ in params.neighbours(i)] for i in ids},
            telemetry_cache=(  # the steps the configured cache covers, in this pool's batches
                rt.telemetry_cache
                if every == rt.telemetry_every
                else -(-rt.telemetry_cache * rt.telemetry_every // every) + 1
            ),
        ),
    )
    try:
        start, clock = wait_to_start(plan, transport, hb)
        core = PoolCore(
            params,
            ids,
            rt.seed,
            mode=plan.mode,
            latency=rt.latency,
            burst=rt.burst and GilbertElliott(**rt.burst),
            start=start,
        )
        core.prepare(start)  # before the clock, as a single agent's tables (agent_process)
        if isinstance(clock, Realtime):
            hb.waiting(max(0.0, clock.epoch - time.time()) + rt.step_bound_s, "the start time")
        result, links = run_pool(
            core,
            transport,
            clock,
            rt.steps,
            telemetry_every=every,
            start=start,
            heartbeat=hb,
        )
        if plan.expect_monitor:
            wait_for_the_monitor(transport, rt, result)
        hb.done(result.steps_done)
    finally:
        transport.close()
    if plan.announce:
        report = {
            "agent": ids[0],
            "agents": list(ids),
            "start": result.start,
            "steps": result.steps_done,
        }
        protocol.announce_result(report | result.counters.as_dict() | {"links": links})
    return result


class _Links:
    """The per-link counters of the pool: the remote senders' from the transport (the same for
    each of their hosted receivers), the co-hosted ones' received at every step collected, and the
    shim's injected drops and the predictions the algorithm used, per link."""

    def __init__(self, core: PoolCore, transport: PooledTransport) -> None:
        self.core, self.transport = core, transport
        index = core.remote_index
        self.remote = core.link_remote
        self.remote_of = np.asarray(
            [index.get(int(j), 0) for j in core.link_sender], dtype=np.int64
        )
        links = len(core.link_sender)
        self.injected = np.zeros(links, dtype=np.int64)
        self.delivered = np.zeros(links, dtype=np.int64)
        self.collected = 0  # steps collected (a co-hosted sender's message is always in)

    def step(self, theta: NDArray[np.bool_], used: NDArray[np.bool_]) -> None:
        self.injected += ~theta
        self.delivered += used
        self.collected += 1

    def table(self) -> dict[str, NDArray[np.int64]]:
        """Every counter per link, in the pool's link order."""
        names = LinkCounters.__slots__
        per_sender = self.transport.counter_table()  # (R, counters)
        if not len(per_sender):
            per_sender = np.zeros((1, len(names)), dtype=np.int64)
        out = {}
        for c, name in enumerate(names):
            local = self.collected if name == "received" else 0
            out[name] = np.where(self.remote, per_sender[self.remote_of, c], local)
        out["injected_drops"] = out["injected_drops"] + self.injected
        return out

    def per_agent(self, table: dict[str, NDArray[np.int64]]) -> dict[str, NDArray[np.int64]]:
        """Each counter summed over each hosted agent's links."""
        k = len(self.core.ids)
        rec = self.core.link_receiver
        return {
            name: np.bincount(rec, weights=v, minlength=k).astype(np.int64)
            for name, v in table.items()
        }


def run_pool(
    core: PoolCore,
    transport: PooledTransport,
    clock: Clock,
    steps: int,
    *,
    telemetry_every: int = 1,
    start: int = 0,
    heartbeat: Heartbeat | NullHeartbeat | None = None,
) -> tuple[AgentResult, dict[str, dict[str, int]]]:
    """Run steps ``start`` … ``steps − 1`` of every hosted agent; returns what was done and the
    counters per sender (summed over its hosted receivers).  Telemetry goes out per agent in
    batches of ``telemetry_every`` steps, the last one when the loop ends for any reason."""
    k, n = len(core.ids), core.params.stages
    links = _Links(core, transport)
    remote = np.zeros((len(transport.neighbours), n))
    present = np.zeros(len(transport.neighbours), dtype=bool)
    rows = np.empty((telemetry_every, k, n + 2))
    count, first = 0, start

    def send() -> None:
        table = links.table()
        sums = links.per_agent(table)
        tails = np.stack([sums[c] for c in COUNTERS], axis=1).astype(np.float64)
        per_link = np.stack(
            [links.delivered, table["injected_drops"], table["lost"]], axis=1
        ).astype(np.float64)
        transport.publish_telemetry_all(first, rows[:count], tails, per_link, core.degree)

    done = start
    warmup = start + min(100, (steps - start) // 10)
    t_warm, cpu_warm, rss_warm = time.perf_counter(), time.thread_time(), float("nan")
    all_warm = time.process_time()
    beat = heartbeat.step if heartbeat is not None else None
    deadline = clock.deadline
    try:
        for m in clock.steps(steps, start):
            if m == warmup:
                t_warm, cpu_warm, rss_warm = time.perf_counter(), time.thread_time(), rss_mb()
                all_warm = time.process_time()
            x_hat = core.predict(m)  # eq4-4, eq4-2, eq4-3
            transport.publish_all(m, x_hat)
            if beat is not None:
                beat(done)
            if count == telemetry_every:  # steps first … m − 1, counters up to m − 1
                send()
                count, first = 0, m
            rec = rows[count]
            rec[:, :n] = core.x  # x(m): u(m) is not applied yet
            rec[:, n] = core.r_seen
            rec[:, n + 1] = core.r_used
            count += 1
            transport.collect_into(m, remote, present, deadline(m))
            core.decide_and_apply(m, remote, present)  # eq4-1, eq4-5
            links.step(core.theta, core.used)
            done = m + 1
    finally:
        count = min(count, done - first)  # a step interrupted before its decision is not reported
        if count:
            send()
    elapsed = time.perf_counter() - t_warm
    timed = done - warmup
    rate = timed / elapsed if timed > 0 and elapsed > 0 else float("nan")
    cpu = per_step(time.thread_time() - cpu_warm, timed)
    every = per_step(time.process_time() - all_warm, timed)
    table = links.table()
    total = LinkCounters(*[int(table[name].sum()) for name in LinkCounters.__slots__])
    by_sender: dict[str, dict[str, int]] = {}
    for e, j in enumerate(core.link_sender.tolist()):
        entry = by_sender.setdefault(str(j), dict.fromkeys(LinkCounters.__slots__, 0))
        for name in LinkCounters.__slots__:
            entry[name] += int(table[name][e])
    result = AgentResult(done - start, total, clock.overruns, rate, rss_warm, start, cpu, every)
    return result, by_sender
