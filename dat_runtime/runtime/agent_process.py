"""One agent process: its plan, and :func:`agent_main` running it to the end of the run.

``dat-runtime agent`` validates the configuration and makes the :class:`AgentPlan`; the agent's
lean second stage (:mod:`dat_runtime.runtime.agent_exec`) runs it.  This module loads no
configuration code (pydantic), nothing of the monitor or the results: an agent process carries
only what it runs.  With ``runtime.journal_dir`` it appends every step it completes to its own
journal there (:mod:`.agent_journal`), and a restarted agent hands its predecessors' steps over.

An agent opens its Zenoh session (:mod:`.session`), builds its transport, waits for its
neighbours (and, with ``expect_monitor``, the monitor), tells the launcher it is ready and waits
for its ``GO`` (:mod:`.protocol`), runs its steps (:func:`dat_runtime.runtime.agent.run_agent`)
behind the fault shim, and stays until the monitor holds its telemetry.  A restarted agent
(``rejoin``) joins the run under way at its current step instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TypeVar

from dat_runtime.core.agent import AgentCore
from dat_runtime.core.params import Mode, Params
from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.agent import AgentResult, run_agent
from dat_runtime.runtime.agent_journal import AgentJournal, hand_over_batches
from dat_runtime.runtime.clock import Clock, Lockstep, Realtime
from dat_runtime.runtime.health import Heartbeat, NullHeartbeat, open_heartbeat
from dat_runtime.runtime.protocol import say
from dat_runtime.runtime.sensor import ExternalSensor, SimulatedSensor
from dat_runtime.runtime.session import Network, open_session, session_mode
from dat_runtime.transport import keys
from dat_runtime.transport.shim import FaultShim, GilbertElliott
from dat_runtime.transport.zenoh_transport import ZenohTransport

__all__ = ["AgentPlan", "AgentSpec", "agent_main"]

_T = TypeVar("_T", bound=ZenohTransport)


@dataclass(frozen=True)
class AgentSpec:
    """What an agent process reads of a validated :class:`~dat_runtime.config.Config`, as plain
    values (made by :func:`dat_runtime.app.agent.agent_spec`): ``dat-runtime agent`` validates,
    then hands this to its lean second stage
    (:mod:`dat_runtime.runtime.agent_exec`), which loads no configuration code."""

    run: str
    steps: int
    seed: int
    clock: str  # lockstep | realtime
    period_ms: float
    collect_fraction: float
    start_at: float | None
    timeout_s: float
    restart_wait_s: float  # lockstep: how long a neighbour that vanished is waited for (0: not)
    ready_timeout_s: float
    sensor: str  # simulated | external
    latency: int
    burst: dict[str, float] | None  # GilbertElliott's arguments
    lease_ms: int
    telemetry_every: int
    telemetry_cache: int  # batches (resolved: config.telemetry_cache_batches)
    monitor_outage_s: float
    kalman: str  # filterpy | numpy
    journal_dir: str | None = None  # where agent-<i>.journal is appended (None: no journal)

    @property
    def step_bound_s(self) -> float:
        """The longest a step may take: lockstep, a silent neighbour is given up on after
        ``timeout_s``; realtime, the period."""
        return self.timeout_s if self.clock == "lockstep" else self.period_ms / 1000.0


@dataclass(frozen=True)
class AgentPlan:
    """Everything one agent process runs with: what the first stage of ``dat-runtime agent``
    hands to the second (:mod:`dat_runtime.runtime.agent_exec`), and :func:`agent_main`'s one
    argument.

    ``announce``: print the launcher protocol's lines (:mod:`.protocol`); ``wait_go``: wait for
    the launcher's ``GO``; ``expect_monitor``: wait for the monitor before starting and for its
    receipt of the telemetry at the end.  ``heartbeat``: write the heartbeat file there every
    ``heartbeat_s`` seconds.  ``rejoin``: a restarted agent joining a run under way.
    ``agent_ids``: the agents of a pooled process (:mod:`.pool`; ``agent_id`` is the first).
    """

    spec: AgentSpec
    params: Params
    agent_id: int
    net: Network
    announce: bool = False
    wait_go: bool = False
    expect_monitor: bool = False
    mode: Mode = Mode.FULL
    heartbeat: Path | None = None
    heartbeat_s: float = 1.0
    rejoin: bool = False
    agent_ids: tuple[int, ...] = ()  # several agents in this process (``--ids``): a pool


def agent_main(plan: AgentPlan) -> AgentResult:
    """Run one agent to the end of the run (or until a signal); returns what it did.

    ``plan.rejoin``: the agent starts with fresh state (the configured initial values) at the
    current step, learnt from its neighbours' newest predictions (lockstep: the earliest of them)
    or from the common start time (realtime), out of step with every neighbour until their
    messages line up (see :mod:`dat_runtime.transport.zenoh_transport`).

    ``plan.agent_ids``: the pooled agents run together (:func:`~.pool.pool_main`).

    With ``plan.announce``, the last line on stdout is ``RESULT <json>``: the first step and the
    steps run, the link counters summed over the neighbours and per neighbour (``links``; the
    launcher's fault summary reads it).
    """
    if plan.agent_ids:  # several agents on one session (docs/scaling.md)
        from dat_runtime.runtime.pool import pool_main

        return pool_main(plan)
    rt, params, agent_id = plan.spec, plan.params, plan.agent_id
    if not 0 <= agent_id < params.n_agents:
        raise ConfigError(f"--id {agent_id}: the graph has agents 0..{params.n_agents - 1}")
    keys.validate_run(rt.run)
    neighbours = params.neighbours(agent_id)
    external = rt.sensor == "external"
    hb = open_heartbeat(
        plan.heartbeat,
        plan.heartbeat_s,
        role="agent",
        ident=agent_id,
        steps=rt.steps,
        step_bound_s=rt.step_bound_s,
    )
    hb.waiting(rt.ready_timeout_s, "the Zenoh session")
    transport = open_transport(
        plan,
        f"agent {agent_id}",
        partial(
            ZenohTransport,
            agent=agent_id,
            neighbours=[j for j, _ in neighbours],
            measurements=external,
            telemetry_cache=rt.telemetry_cache,
        ),
    )
    feed = _ExternalFeed(transport) if external else None
    journal: AgentJournal | None = None
    try:
        journal = _open_journal(plan)
        start, clock = wait_to_start(plan, transport, hb)
        if journal is not None:
            _hand_over(plan, journal, transport, start)
        shim = FaultShim(
            transport,
            seed=rt.seed,
            drop_prob=dict(neighbours),
            model=params.drop_model,
            latency=rt.latency,
            burst=rt.burst and GilbertElliott(**rt.burst),
            tau=params.tau,
            stages=params.stages,
        )
        if feed is not None:
            sensor = feed
        else:
            sensor = SimulatedSensor(params, agent_id, rt.seed)
            for m in range(start):  # the simulated world went on while this agent was down
                sensor.read(m)
                sensor.advance(m)
        core = AgentCore(params, agent_id, plan.mode, kalman=rt.kalman, command=shim.command)
        # the first step's tables (inputs, drops, draws: a chunk of steps each) are made before
        # the clock starts, so that the first step costs what any step does: under the realtime
        # clock every agent's first step starts at the same instant, with a deadline
        core.prepare(start)
        shim.theta(start)
        sensor.prepare(start)
        if isinstance(clock, Realtime):  # it sleeps until the common epoch
            hb.waiting(max(0.0, clock.epoch - time.time()) + rt.step_bound_s, "the start time")
        result = run_agent(
            core,
            shim,
            clock,
            sensor,
            rt.steps,
            telemetry_every=rt.telemetry_every,
            start=start,
            heartbeat=hb,
            journal=journal,
        )
        links = {str(j): c.as_dict() for j, c in shim.counters().items()}
        if plan.expect_monitor:
            wait_for_the_monitor(transport, rt, result)
        hb.done(result.steps_done)
    finally:
        if journal is not None:
            journal.close()
        transport.close()
        if feed is not None:
            ext = feed.sensor
            say(
                f"agent {agent_id}: external measurements received {ext.received}, "
                f"stale {ext.stale}, invalid {transport.measurement_invalid}"
            )
    if plan.announce:
        report = {"agent": agent_id, "start": result.start, "steps": result.steps_done}
        protocol.announce_result(report | result.counters.as_dict() | {"links": links})
    return result


def open_transport(plan: AgentPlan, who: str, make: Callable[..., _T]) -> _T:
    """The process's Zenoh session (:func:`~.session.open_session`, ``who`` names the process in
    its errors) and its transport on it: ``make(session, **shared)``, ``shared`` being the
    keyword arguments every agent process's transport takes from the plan (it owns the session;
    the run, the stages, the collect's timeout, rejoin, the final step, the wait for a vanished
    neighbour, holding while a client is cut off).  ``make`` gives the rest, e.g.
    ``partial(ZenohTransport, agent=i, neighbours=…)``.  If it raises, the session is closed: an
    open session left behind can hang the exit (docs/runtime.md, "Platform facts")."""
    rt = plan.spec
    session = open_session(plan.net, rt.lease_ms, rt.ready_timeout_s, who)
    try:
        return make(
            session,
            own_session=True,
            run=rt.run,
            n=plan.params.stages,
            timeout=rt.timeout_s,
            hold_when_cut_off=session_mode(plan.net) == "client",
            rejoin=plan.rejoin,
            final_step=rt.steps - 1,
            vanished_wait=rt.restart_wait_s,
        )
    except BaseException:
        session.close()
        raise


def wait_to_start(
    plan: AgentPlan, transport: ZenohTransport, hb: Heartbeat | NullHeartbeat
) -> tuple[int, Clock]:
    """Wait until the agent can start (its neighbours, the monitor, the launcher's GO); returns
    its first step and its clock."""
    rt = plan.spec
    if plan.rejoin:
        clock = _clock(rt, None if rt.clock == "lockstep" else rt.start_at)
        hb.waiting(rt.ready_timeout_s, "a neighbour's step")
        start = _rejoin_step(transport, rt, clock)
    else:
        hb.waiting(rt.ready_timeout_s, "the neighbours")
        transport.wait_ready(rt.ready_timeout_s)
        start = 0
    if plan.expect_monitor:
        hb.waiting(rt.ready_timeout_s, "the monitor")
        transport.wait_telemetry_ready(rt.ready_timeout_s)
    if plan.announce:
        protocol.announce_ready()
    if not plan.rejoin:
        if plan.wait_go:
            hb.waiting(rt.ready_timeout_s, "the launcher's GO")
        clock = _clock(rt, protocol.wait_go() if plan.wait_go else None)
    return start, clock


def _open_journal(plan: AgentPlan) -> AgentJournal | None:
    """The agent's journal in ``spec.journal_dir`` (None: none): started afresh by a first
    process, reopened by a restarted one (:mod:`.agent_journal`)."""
    rt = plan.spec
    if rt.journal_dir is None:
        return None
    try:
        return AgentJournal(
            Path(rt.journal_dir),
            run=rt.run,
            agent=plan.agent_id,
            steps=rt.steps,
            seed=rt.seed,
            stages=plan.params.stages,
            rejoin=plan.rejoin,
        )
    except OSError as err:
        raise ConfigError(f"runtime.journal_dir: {err}") from None


def _hand_over(
    plan: AgentPlan, journal: AgentJournal, transport: ZenohTransport, start: int
) -> None:
    """Before its first step ``start``: a restarted agent hands over, as telemetry batches, what
    its predecessors journaled and the monitor does not hold as far as its last receipt says;
    then the journal marks this process's start."""
    if journal.segments:
        held = transport.acknowledged(0)  # steps 0 … held − 1, by the newest receipt
        every, stages = plan.spec.telemetry_every, plan.params.stages
        batches = hand_over_batches(journal.segments, start, lambda m: m >= held, every, stages)
        for first, values in batches:
            transport.publish_telemetry(first, values)
        steps = sum(len(s.steps) for s in journal.segments)
        say(
            f"agent {plan.agent_id}: handed over {len(batches)} telemetry batches of the "
            f"{steps} steps its predecessors journaled (the monitor held {held})"
        )
    journal.begin(start)


def _clock(rt: AgentSpec, epoch: float | None) -> Clock:
    if rt.clock == "lockstep":
        return Lockstep()
    if epoch is None:
        epoch = rt.start_at
    if epoch is None:
        raise ConfigError(
            "runtime.start_at: a realtime agent started on its own needs the common start time "
            "(Unix seconds), e.g. --set runtime.start_at=$(($(date +%s) + 30)) on every host"
        )
    return Realtime(rt.period_ms / 1000.0, epoch, rt.collect_fraction)


def _rejoin_step(transport: ZenohTransport, rt: AgentSpec, clock: Clock) -> int:
    """The step a restarted agent starts at: the earliest of its neighbours' newest published steps
    (lockstep), or the step after the one the common clock is in (realtime)."""
    transport.wait_ready(rt.ready_timeout_s, any_neighbour=True)
    if isinstance(clock, Realtime):
        start = clock.current() + 1
    else:
        newest = transport.newest_steps(min(5.0, rt.ready_timeout_s))
        if not newest:
            raise TransportError("rejoin: no neighbour told its step")
        # the earliest: the neighbours may have drifted apart while this agent was down (a leaf
        # on its far side ran on alone); the ones ahead then wait for it while it catches up
        start = min(newest.values())
    start = min(start, rt.steps)
    transport.start_at(start)
    say(f"agent {transport.agent}: rejoining at step {start} with fresh state")
    return start


def wait_for_the_monitor(transport: ZenohTransport, rt: AgentSpec, result: AgentResult) -> None:
    """Stay (and keep serving the telemetry cache) until the monitor holds every step, at most
    ``runtime.monitor_outage_s``: a monitor that is down or restarting recovers them from the
    cache."""
    agent, done = transport.agent, result.steps_done
    first = min(1.0, rt.monitor_outage_s)
    held = transport.wait_acknowledged(done, first, result.start)
    if held < done:
        say(
            f"agent {agent}: {done} steps done, the monitor holds {held}; "
            f"waiting for it (runtime.monitor_outage_s = {rt.monitor_outage_s:g} s)"
        )
        held = transport.wait_acknowledged(done, rt.monitor_outage_s - first, result.start)
    if held < done:
        say(
            f"agent {agent}: the monitor holds {held} of {done} steps "
            f"after {rt.monitor_outage_s:g} s (runtime.monitor_outage_s); exiting"
        )


class _ExternalFeed:
    """The transport's measurement subscriber feeding an :class:`ExternalSensor`."""

    def __init__(self, transport: ZenohTransport) -> None:
        self.sensor = ExternalSensor()
        self._transport = transport

    def read(self, m: int) -> tuple[float | None, float]:
        self._transport.drain_measurements(self.sensor.offer)
        return self.sensor.read(m)

    def prepare(self, m: int) -> None:
        """Nothing to make ahead: an external measurement is whatever arrived by step m."""

    def advance(self, m: int) -> None:
        pass
