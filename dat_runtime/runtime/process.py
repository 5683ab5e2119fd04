"""The three long-running processes: an agent, the monitor and a router (DESIGN §4).

Each is started on its own (``dat-runtime agent|monitor|router``) or by the launcher
(``dat-runtime run``).  With ``announce=True`` a process prints one protocol line on stdout when
it is ready (``READY``) and, for agents, then waits for ``GO <epoch>`` on stdin, so a launcher can
start every agent at once on a common epoch.  Everything meant for people goes to stderr.

SIGTERM and SIGINT end a process cleanly: the Zenoh session is closed (no exit hang, NOTES.md), the
monitor still writes what it has.  This holds for a process that is PID 1 (a container's entry
point): the handlers are Python's own, and no wait blocks in native code for long (a client's
connection attempts last :data:`ATTEMPT_MS` each), so the kernel delivers the signal and Python acts
on it.

A client session (``mode: client``) keeps trying its connect endpoints until
``runtime.ready_timeout_s`` has passed, so processes may be started in any order: agents and the
monitor before their router.

With a heartbeat path, each process writes its heartbeat file (:mod:`dat_runtime.runtime.health`)
from its own main loop: ``dat-runtime health`` then tells a stuck process from a working one.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh
import zenoh.ext

from dat_runtime.core.agent import AgentCore
from dat_runtime.core.params import Mode, Params
from dat_runtime.errors import CodecError, ConfigError, TransportError
from dat_runtime.runtime.agent import AgentResult, run_agent
from dat_runtime.runtime.clock import Clock, Lockstep, Realtime
from dat_runtime.runtime.health import open_heartbeat
from dat_runtime.runtime.journal import NAME as JOURNAL_NAME
from dat_runtime.runtime.journal import RECOVERED, Journal, Record, config_digest
from dat_runtime.runtime.journal import START as JOURNAL_START
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.sensor import ExternalSensor, SimulatedSensor
from dat_runtime.transport import codec, keys
from dat_runtime.transport.shim import FaultShim, GilbertElliott
from dat_runtime.transport.zenoh_errors import undeclare, zenoh_errors
from dat_runtime.transport.zenoh_transport import Mode as ZMode
from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

if TYPE_CHECKING:  # an agent process never loads the configuration code (pydantic): see AgentSpec
    from dat_runtime import config as cfg_mod

__all__ = [
    "ATTEMPT_MS",
    "AgentPlan",
    "AgentSpec",
    "Network",
    "Stopped",
    "agent_main",
    "monitor_main",
    "router_main",
    "on_signals",
    "open_session",
]

ATTEMPT_MS = 1000
"""A client's connection attempt lasts this long; between attempts signals are handled."""

_TICK_S = 0.05
"""The monitor's longest sleep while no telemetry comes: it then sends acks, checks liveliness and
reports progress."""

_COALESCE_S = 0.005
"""Woken by telemetry, the monitor waits this long before it takes what came: the agents of a
lockstep run send their batches of the same steps within a few ms, and one wake for all of them
costs less on the cores it shares with the agents than one wake each."""

_ACK_EVERY_S = 0.2
"""The monitor's receipts go out at most this often (each is an fsync of the journal and a put per
agent); the agents need them only when they finish, and the last ones are sent at once."""


class Stopped(Exception):
    """SIGTERM or SIGINT arrived."""


def _ignored(signum: int, frame: Any) -> None:
    pass


_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def ignore_signals() -> None:
    """From now on SIGTERM, SIGINT and SIGHUP are ignored (used while writing results).

    By a handler that does nothing, not SIG_IGN: a signal that arrived just before, whose Python
    handler has not run yet, would otherwise raise "OSError: Signal 15 ignored due to race
    condition" wherever the main thread is.
    """
    for sig in _STOP_SIGNALS:
        signal.signal(sig, _ignored)


class _SignalsNoted:
    """Inside ``with``, the first SIGTERM, SIGINT or SIGHUP is noted in ``name``, not raised
    (the later ones are ignored, as after :func:`on_signals`' first); the code inside looks at
    ``name`` where it has nothing half done.  Leaving without a signal puts the handlers back.

    For the monitor's loop: a :class:`Stopped` raised wherever the main thread happened to be lost
    the telemetry it had just taken off its queue.  At a Ctrl-C that was typically one agent's
    last batch: the agents send it as the signal arrives, the monitor's main thread (the signal
    went to one of Zenoh's threads) wakes with that batch from ``get``, and only then runs the
    handler, before the batch is kept."""

    def __init__(self) -> None:
        self.name: str | None = None

    def _note(self, signum: int, frame: Any) -> None:
        ignore_signals()
        self.name = signal.Signals(signum).name

    def __enter__(self) -> _SignalsNoted:
        self._old = {sig: signal.getsignal(sig) for sig in _STOP_SIGNALS}
        for sig in _STOP_SIGNALS:
            signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.name is None:
            for sig, handler in self._old.items():
                signal.signal(sig, handler)


def on_signals(*, die_with_parent: bool = False) -> None:
    """Turn SIGTERM, SIGINT and SIGHUP into :class:`Stopped` in the main thread.

    Only the first: the ones after it are ignored, so a second signal cannot cut short the clean
    stop the first began (a terminal's Ctrl-C reaches a whole process group, and the launcher's
    SIGTERM then follows it; it used to interrupt an agent's last telemetry flush).  SIGKILL
    still ends a process.

    ``die_with_parent``: ask Linux to send SIGTERM when the parent (a launcher) dies, even by
    SIGKILL, so a launched process is never left behind.
    """

    def handler(signum: int, frame: Any) -> None:
        ignore_signals()
        raise Stopped(signal.Signals(signum).name)

    for sig in _STOP_SIGNALS:
        signal.signal(sig, handler)
    if die_with_parent and sys.platform == "linux":
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
        if os.getppid() == 1:  # the parent is already gone
            raise Stopped("parent exited")


@dataclass(frozen=True)
class Network:
    """Where a process's Zenoh session listens and connects.

    ``mode`` None: the config file's mode, else peer; empty ``listen`` / ``connect``: the config
    file's endpoints, else none.
    """

    mode: ZMode | None = "peer"
    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    config_file: str | None = None

    def zenoh_config(
        self, lease_ms: int | None = None, connect_timeout_ms: int = 10_000
    ) -> zenoh.Config:
        return make_config(
            mode=self.mode,
            listen=self.listen,
            connect=self.connect,
            config_file=self.config_file,
            lease_ms=lease_ms,
            connect_timeout_ms=connect_timeout_ms,
        )


def open_session(net: Network, lease_ms: int | None, wait_s: float, who: str = "") -> zenoh.Session:
    """Open ``net``'s session.  A client retries its connect endpoints for up to ``wait_s``
    seconds, in attempts of :data:`ATTEMPT_MS` (a signal is acted on between two attempts).
    ``who`` names the process in the error."""
    config = net.zenoh_config(lease_ms, ATTEMPT_MS)
    client = json.loads(config.get_json("mode")) == "client"
    deadline = time.monotonic() + wait_s
    prefix = f"{who}: " if who else ""
    waited = False
    while True:
        endpoints = ", ".join(_endpoints(config, "connect/endpoints")) or "none"
        try:
            context = f"{prefix}opening the Zenoh session failed (connect endpoints: {endpoints})"
            with zenoh_errors(TransportError, context):
                session = zenoh.open(config)
        except TransportError:
            if not client or time.monotonic() >= deadline:
                raise
            if not waited:
                _say(f"waiting for a Zenoh router at {endpoints} (up to {wait_s:.0f} s)")
                waited = True
            config = net.zenoh_config(lease_ms, ATTEMPT_MS)  # used up by open
            continue
        if waited:
            _say("connected to the Zenoh router")
        return session


def _mode(net: Network) -> str:
    """The Zenoh mode ``net`` opens in (its own, or its config file's)."""
    return json.loads(net.zenoh_config().get_json("mode"))


def _endpoints(config: zenoh.Config, key: str) -> list[str]:
    """``listen/endpoints`` or ``connect/endpoints``: a list, or one list per mode in a file."""
    value = json.loads(config.get_json(key)) or []
    if isinstance(value, dict):
        value = value.get(json.loads(config.get_json("mode")) or "peer", [])
    return [str(v) for v in value]


def _say(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _announce(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _wait_go() -> float:
    """Block until the launcher writes ``GO <epoch>``; returns the epoch (time.time() seconds)."""
    line = sys.stdin.readline()
    parts = line.split()
    if len(parts) != 2 or parts[0] != "GO":
        raise TransportError(f"expected 'GO <epoch>' from the launcher, got {line!r}")
    return float(parts[1])


@dataclass(frozen=True)
class AgentSpec:
    """What an agent process reads of a validated :class:`~dat_runtime.config.Config`, as plain
    values: ``dat-runtime agent`` validates, then hands this to its lean second stage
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
    telemetry_cache: int  # batches (resolved: cfg_mod.telemetry_cache_batches)
    monitor_outage_s: float
    kalman: str  # filterpy | numpy

    @classmethod
    def of(cls, cfg: cfg_mod.Config) -> AgentSpec:
        from dat_runtime import config as cfg_mod

        rt = cfg.runtime
        return cls(
            run=rt.run,
            steps=cfg.run.steps,
            seed=cfg.run.seed,
            clock=rt.clock,
            period_ms=rt.period_ms,
            collect_fraction=rt.collect_fraction,
            start_at=rt.start_at,
            timeout_s=rt.timeout_s,
            restart_wait_s=rt.restart_wait_s or 0.0,
            ready_timeout_s=rt.ready_timeout_s,
            sensor=rt.sensor,
            latency=rt.latency,
            burst=None if rt.burst is None else rt.burst.model_dump(),
            lease_ms=rt.lease_ms,
            telemetry_every=cfg_mod.telemetry_batch(cfg),
            telemetry_cache=cfg_mod.telemetry_cache_batches(cfg),
            monitor_outage_s=rt.monitor_outage_s,
            kalman=rt.kalman,
        )


@dataclass(frozen=True)
class AgentPlan:
    """Everything :func:`agent_main` is called with: what the first stage of ``dat-runtime agent``
    passes to the second (see :mod:`dat_runtime.runtime.agent_exec`)."""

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

    def run(self) -> AgentResult:
        return agent_main(
            self.spec,
            self.params,
            self.agent_id,
            self.net,
            announce=self.announce,
            wait_go=self.wait_go,
            expect_monitor=self.expect_monitor,
            mode=self.mode,
            heartbeat=self.heartbeat,
            heartbeat_s=self.heartbeat_s,
            rejoin=self.rejoin,
        )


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


class _ExternalFeed:
    """The transport's measurement subscriber feeding an :class:`ExternalSensor`."""

    def __init__(self, transport: ZenohTransport) -> None:
        self.sensor = ExternalSensor()
        self._transport = transport

    def read(self, m: int) -> tuple[float | None, float]:
        self._transport.drain_measurements(self.sensor.offer)
        return self.sensor.read(m)

    def advance(self, m: int) -> None:
        pass


def agent_main(
    spec: AgentSpec,
    params: Params,
    agent_id: int,
    net: Network,
    *,
    announce: bool = False,
    wait_go: bool = False,
    expect_monitor: bool = False,
    mode: Mode = Mode.FULL,
    heartbeat: Path | None = None,
    heartbeat_s: float = 1.0,
    rejoin: bool = False,
) -> AgentResult:
    """Run one agent to the end of the run (or until a signal); returns what it did.

    ``heartbeat``: write the heartbeat file there every ``heartbeat_s`` seconds.

    ``rejoin``: this is a restarted agent joining a run under way.  It starts with fresh state (the
    configured initial values) at the current step, learnt from its neighbours' newest predictions
    (lockstep: the earliest of them) or from the common start time (realtime), out of step with
    every neighbour until their messages line up (see :mod:`dat_runtime.transport.zenoh_transport`).

    With ``announce``, the last line on stdout is ``RESULT <json>``: the first step and the steps
    run, the link counters summed over the neighbours and per neighbour (``links``; the launcher's
    fault summary reads it).
    """
    if not 0 <= agent_id < params.n_agents:
        raise ConfigError(f"--id {agent_id}: the graph has agents 0..{params.n_agents - 1}")
    rt = spec
    keys.validate_run(rt.run)
    neighbours = params.neighbours(agent_id)
    external = rt.sensor == "external"
    # the longest a step may take: lockstep, a silent neighbour is given up on after timeout_s
    step_bound = rt.timeout_s if rt.clock == "lockstep" else rt.period_ms / 1000.0
    hb = open_heartbeat(
        heartbeat,
        heartbeat_s,
        role="agent",
        ident=agent_id,
        steps=rt.steps,
        step_bound_s=step_bound,
    )
    hb.waiting(rt.ready_timeout_s, "the Zenoh session")
    session = open_session(net, rt.lease_ms, rt.ready_timeout_s, f"agent {agent_id}")
    try:
        transport = ZenohTransport(
            session,
            own_session=True,
            run=rt.run,
            agent=agent_id,
            neighbours=[j for j, _ in neighbours],
            n=params.stages,
            timeout=rt.timeout_s,
            measurements=external,
            telemetry_cache=rt.telemetry_cache,
            hold_when_cut_off=_mode(net) == "client",
            rejoin=rejoin,
            final_step=rt.steps - 1,
            vanished_wait=rt.restart_wait_s,
        )
    except BaseException:
        session.close()  # an open session left behind can hang the exit (NOTES.md)
        raise
    feed = _ExternalFeed(transport) if external else None
    try:
        start = 0
        if rejoin:
            epoch = None if rt.clock == "lockstep" else rt.start_at
            clock = _clock(rt, epoch)
            hb.waiting(rt.ready_timeout_s, "a neighbour's step")
            start = _rejoin_step(transport, rt, clock, rt.steps)
        else:
            hb.waiting(rt.ready_timeout_s, "the neighbours")
            transport.wait_ready(rt.ready_timeout_s)
        if expect_monitor:
            hb.waiting(rt.ready_timeout_s, "the monitor")
            transport.wait_telemetry_ready(rt.ready_timeout_s)
        if announce:
            _announce("READY")
        if not rejoin:
            if wait_go:
                hb.waiting(rt.ready_timeout_s, "the launcher's GO")
            clock = _clock(rt, _wait_go() if wait_go else None)
        burst = rt.burst and GilbertElliott(**rt.burst)
        shim = FaultShim(
            transport,
            seed=rt.seed,
            drop_prob=dict(neighbours),
            model=params.drop_model,
            latency=rt.latency,
            burst=burst,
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
        if isinstance(clock, Realtime):  # it sleeps until the common epoch
            hb.waiting(max(0.0, clock.epoch - time.time()) + step_bound, "the start time")
        result = run_agent(
            AgentCore(params, agent_id, mode, kalman=rt.kalman, command=shim.command),
            shim,
            clock,
            sensor,
            rt.steps,
            telemetry_every=rt.telemetry_every,
            start=start,
            heartbeat=hb,
        )
        links = {str(j): c.as_dict() for j, c in shim.counters().items()}
        if expect_monitor:
            # stay (and keep serving the telemetry cache) until the monitor holds every step:
            # a monitor that is down or restarting recovers them from the cache
            first = min(1.0, rt.monitor_outage_s)
            held = transport.wait_acknowledged(result.steps_done, first, result.start)
            if held < result.steps_done:
                _say(
                    f"agent {agent_id}: {result.steps_done} steps done, the monitor holds {held}; "
                    f"waiting for it (runtime.monitor_outage_s = {rt.monitor_outage_s:g} s)"
                )
                held = transport.wait_acknowledged(
                    result.steps_done, rt.monitor_outage_s - first, result.start
                )
            if held < result.steps_done:
                _say(
                    f"agent {agent_id}: the monitor holds {held} of {result.steps_done} steps "
                    f"after {rt.monitor_outage_s:g} s (runtime.monitor_outage_s); exiting"
                )
        hb.done(result.steps_done)
    finally:
        transport.close()
        if feed is not None:
            ext = feed.sensor
            _say(
                f"agent {agent_id}: external measurements received {ext.received}, "
                f"stale {ext.stale}, invalid {transport.measurement_invalid}"
            )
    if announce:
        report = {"agent": agent_id, "start": result.start, "steps": result.steps_done}
        _announce("RESULT " + json.dumps(report | result.counters.as_dict() | {"links": links}))
    return result


def _rejoin_step(transport: ZenohTransport, rt: AgentSpec, clock: Clock, steps: int) -> int:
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
    start = min(start, steps)
    transport.start_at(start)
    _say(f"agent {transport.agent}: rejoining at step {start} with fresh state")
    return start


def monitor_main(
    cfg: cfg_mod.Config,
    params: Params,
    net: Network,
    out: Path,
    *,
    announce: bool = False,
    idle_timeout_s: float = 30.0,
    all_stages: bool = False,
    progress: Any = None,
    dashboard: Any = None,
    resume: bool = False,
    heartbeat: Path | None = None,
    heartbeat_s: float = 1.0,
) -> tuple[TraceAssembler, bool]:
    """Collect telemetry until every step of every agent is in, the agents are all gone and quiet,
    nothing arrived for ``idle_timeout_s``, or a signal; write the results directory.

    Every payload taken in is appended to the journal in ``out`` (:mod:`.journal`) before the
    agent is told (the ack on ``dat/<run>/agent/<i>/ack``) that the monitor holds those steps.
    ``resume``: a monitor restarted after a crash replays the journal it finds there, then
    recovers what it missed from the agents' telemetry caches (zenoh-ext advanced subscriber:
    the history of every agent it is connected to when it subscribes, for which it first waits
    up to 5 s, and heartbeat-driven recovery of missed samples); a hole in an agent's steps that
    is still there after a second is asked for again from that agent's cache (:class:`_Refill`).
    Without ``resume`` the journal starts afresh.

    ``dashboard``: a :class:`dat_runtime.dashboard.sink.RerunSink` target; completed steps are
    streamed to it as they come in.  ``heartbeat``: write the heartbeat file there every
    ``heartbeat_s`` seconds (its step: the steps complete from every agent).  Returns the
    assembler and whether the run was complete.
    """
    from dat_runtime.config import telemetry_cache_batches

    rt = cfg.runtime
    keys.validate_run(rt.run)
    steps = cfg.run.steps
    asm = TraceAssembler(params, steps)

    def cut_off(session: zenoh.Session) -> bool:
        # a client without its router sees every agent vanish (a router restart): not the end
        return net.mode == "client" and not session.info.routers_zid()

    run_id = codec.run_id(rt.run)
    started = time.time()  # samples stamped earlier than this come from an agent's cache
    config = cfg.model_dump(mode="json")
    journal = Journal(out / JOURNAL_NAME, config_digest(config), resume=resume)
    tally = _Tally()
    for rec in journal.records():
        if rec.agent == JOURNAL_START:
            tally.starts += 1
            continue
        fresh = _take_payload(asm, rec.payload, rec.agent, run_id, steps)
        tally.from_journal += fresh
        if rec.flags & RECOVERED:
            tally.recovered += fresh
    tally.starts += 1
    journal.append([Record(JOURNAL_START, 0, b"")])
    if resume:
        cut = journal.cut_bytes
        torn = f", a torn last record of {cut} bytes cut off" if cut else ""
        _say(
            f"monitor: resumed (start {tally.starts}): {tally.from_journal} (step, agent) records "
            f"from the journal{torn}"
        )
    feed: _DashboardFeed | None = None
    hb = open_heartbeat(heartbeat, heartbeat_s, role="monitor", steps=steps)
    hb.waiting(rt.ready_timeout_s, "the Zenoh session")
    stopped = False
    try:
        session = open_session(net, rt.lease_ms, rt.ready_timeout_s, who="monitor")
    except BaseException:
        journal.close()
        raise
    try:
        if dashboard is not None:
            feed = _DashboardFeed(asm, dashboard)
        live = session.liveliness().declare_subscriber(
            keys.all_alive(rt.run), zenoh.handlers.FifoChannel(1024), history=True
        )
        seen: set[int] = set()
        alive: set[int] = set()

        def poll_alive() -> None:
            while (tok := live.try_recv()) is not None:
                try:
                    j = keys.agent_of(str(tok.key_expr), rt.run)
                except (CodecError, ConfigError):
                    continue
                if tok.kind == zenoh.SampleKind.PUT:
                    alive.add(j)
                    seen.add(j)
                else:
                    alive.discard(j)

        if resume:
            # the subscriber's history query reaches the agents it is connected to when it is
            # declared: first wait (a little) for the agents that are still there.  (Late
            # publisher detection is off: checked with zenoh 1.10.2, its query for a publisher
            # races the first one, and the older part of that publisher's cache can be lost.)
            until = time.monotonic() + _RESUME_WAIT_S
            while len(alive) < params.n_agents and time.monotonic() < until:
                time.sleep(0.01)
                poll_alive()
            if len(alive) < params.n_agents:
                # the history query reaches only these: an absent agent that still publishes is
                # taken from its first live sample on (zenoh-ext starts a new source there), and
                # its earlier steps come from _Refill
                _say(
                    f"monitor: {len(alive)} of {params.n_agents} agents present when subscribing "
                    f"(agents {sorted(alive)})"
                )
        # queued by the subscriber's callback: the loop below sleeps until telemetry arrives (or
        # a housekeeping tick), it does not poll (a monitor waking every few ms slowed the agents
        # it shares the cores with).  A Queue, not a SimpleQueue: with Python 3.11 a signal whose
        # handler returns (as _SignalsNoted's does) during SimpleQueue.get(timeout) near its end
        # makes it wait for the next put, forever once the agents are gone
        inbox: queue.Queue[zenoh.Sample] = queue.Queue()
        sub = zenoh.ext.declare_advanced_subscriber(
            session,
            keys.all_telemetry(rt.run),
            inbox.put,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=False),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
            subscriber_detection=True,
        )
        token = session.liveliness().declare_token(keys.monitor_alive(rt.run))
        acks = _Acks(session, journal, asm, rt.run, run_id)
        refill = _Refill(session, asm, rt.run, inbox.put)
        if announce:
            _announce("READY")

        def take(wait: float = 0.0) -> bool:
            """Drain the queued telemetry into the assembler and the journal; with ``wait``,
            first wait up to that long for some."""
            try:
                samples = [inbox.get(timeout=wait)] if wait > 0 else []
            except queue.Empty:
                return False
            if samples:
                time.sleep(_COALESCE_S)  # the other agents' batches of these steps are coming
            samples += [inbox.get_nowait() for _ in range(inbox.qsize())]  # the one consumer
            batch = []
            for sample in samples:
                rec = _take_telemetry(asm, sample, run_id, rt.run, steps, started, tally)
                if rec is not None:
                    batch.append(rec)
            journal.append(batch)
            return bool(batch)

        # the idle clock starts once an agent is there (agents may be started by hand, later);
        # until then the monitor waits ready_timeout_s as well
        last_data = time.monotonic() + (0.0 if seen else rt.ready_timeout_s)
        last_report = 0.0
        idle = False
        # a signal stops the loop at its next turn: raised where it lands, it lost what take()
        # had just taken off the queue (see _SignalsNoted)
        signals = _SignalsNoted()
        try:
            with signals:
                while not asm.done() and signals.name is None:
                    got = take(_TICK_S if idle else 0.0)  # idle: sleep until telemetry, or a tick
                    idle = not got
                    first = not seen
                    poll_alive()
                    now = time.monotonic()
                    if first and seen:
                        last_data = now
                    if got:
                        last_data = now
                    elif seen and not alive and now - last_data > 3.0 and not cut_off(session):
                        break  # every agent that was here is gone, and nothing more is arriving
                    elif now - last_data > idle_timeout_s:
                        break
                    acks.send(now)
                    refill.check(now)
                    hb.step(asm.complete_upto() + 1)
                    if now - last_report > 0.25:
                        if progress is not None:
                            progress(asm.live())
                        if feed is not None:
                            feed.update(asm.complete_upto() + 1)
                        last_report = now
                if asm.done() and signals.name is None:
                    # the agents wait for the receipt of their last steps: stay until they are gone
                    # (or a few seconds), repeating it
                    acks.send(time.monotonic(), force=True)
                    end = time.monotonic() + 5.0
                    while alive and time.monotonic() < end and signals.name is None:
                        time.sleep(0.01)
                        poll_alive()
                        acks.send(time.monotonic())
        except Stopped:  # one that came just before the handlers were swapped
            stopped = True
        stopped = stopped or signals.name is not None
        ignore_signals()  # from here on a Ctrl-C or the launcher's SIGTERM must not lose results
        if stopped:
            # the agents flush their last telemetry batch as they stop: keep draining a moment
            quiet_until = time.monotonic() + 1.0
            while time.monotonic() < quiet_until and not asm.done():
                if take():
                    quiet_until = max(quiet_until, time.monotonic() + 0.3)
                else:
                    time.sleep(0.005)
        take()
        undeclare(token, live, sub)
    except BaseException:
        if feed is not None:
            feed.sink.stop_viewer()
        raise
    finally:
        session.close()
        journal.close()
    if progress is not None:
        progress(asm.live())
    hb.waiting(60.0, "the results to be written")
    asm.write(
        out,
        config=config,
        source={
            "source": "run",
            "mode": "full",
            "trials": 1,
            "steps": steps,
            "seed": cfg.run.seed,
            "clock": rt.clock,
            "complete": asm.done(),
            "interrupted": stopped,
            "recovery": {
                "monitor_starts": tally.starts,
                "records_from_journal": tally.from_journal,
                "records_recovered": tally.recovered,
                "cache_queries": refill.queries,
                "telemetry_cache_batches": telemetry_cache_batches(cfg),
            },
        },
        all_stages=all_stages,
    )
    if feed is not None:  # after the results are safe: the dashboard can only fail on its own
        try:
            feed.update(int(np.flatnonzero(asm.have.any(axis=1))[-1]) + 1 if asm.have.any() else 0)
            feed.sink.close()
        except ConfigError as err:
            _say(f"monitor: {err}")
        finally:
            feed.sink.stop_viewer()  # a served viewer lives as long as the monitor
    hb.done(asm.complete_upto() + 1)
    return asm, asm.done()


_RESUME_WAIT_S = 5.0  # a resumed monitor waits at most this long for the agents still running


@dataclass
class _Tally:
    starts: int = 0  # monitor starts on this journal, this one included
    from_journal: int = 0  # (step, agent) records replayed from the journal
    recovered: int = 0  # records published before the monitor that took them in had started


class _Acks:
    """The monitor's receipts: per agent, the newest run of its consecutive steps in the journal
    (begin, end; begin 0 when held from step 0 on, later for a restarted agent whose predecessor
    left a gap), sent when it changes and every second anyway (a receipt sent just as an agent
    subscribes can be lost)."""

    def __init__(
        self, session: zenoh.Session, journal: Journal, asm: TraceAssembler, run: str, run_id: int
    ) -> None:
        self._session, self._journal, self._asm = session, journal, asm
        self._run, self._run_id = run, run_id
        self._sent = np.zeros((asm.params.n_agents, 2), dtype=np.int64)
        self._last, self._last_all = 0.0, 0.0

    def send(self, now: float, *, force: bool = False) -> None:
        if not force and now - self._last < _ACK_EVERY_S:
            return
        self._last = now
        begin, held = self._asm.held()
        every = force or now - self._last_all > 1.0
        if every:
            self._last_all = now
        todo = [
            i
            for i in range(len(held))
            if held[i] > 0 and (every or (begin[i], held[i]) != tuple(self._sent[i]))
        ]
        if not todo:
            return
        self._journal.sync()  # a receipt only for what is on disk
        n = self._asm.params.stages
        for i in todo:
            self._session.put(
                keys.ack(self._run, i),
                codec.encode(codec.Kind.ACK, self._run_id, i, int(held[i]), n, [begin[i]]),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._sent[i] = (begin[i], held[i])


class _Refill:
    """Asks an agent's telemetry cache again for steps the monitor still misses below the newest
    it holds from that agent (a hole, not a missing tail: heartbeats recover a tail).

    zenoh-ext's advanced subscriber asks the caches when it is declared, then recovers only
    samples after the first one it delivered from each source.  Checked with zenoh 1.10.2: when
    an agent's live batch arrives just as that history query ends, the subscriber can deliver
    from the live batch on and drop the history replies it did get, so a resumed monitor misses
    the agent's steps from the end of its journal to that batch, for good.  A hole that is still
    there after ``after_s`` is asked for with a plain ``get`` on the agent's cache
    (:func:`keys.telemetry_cache`); the replies go where the subscriber's samples go.  At most
    ``tries`` times per agent and hole, ``every_s`` apart: a hole the cache no longer holds (a
    bounded cache, a restarted agent's gap) stays."""

    def __init__(
        self,
        session: zenoh.Session,
        asm: TraceAssembler,
        run: str,
        deliver: Any,
        *,
        after_s: float = 1.0,
        every_s: float = 2.0,
        tries: int = 3,
        timeout_s: float = 10.0,
    ) -> None:
        self._session, self._asm, self._run, self._deliver = session, asm, run, deliver
        self._after, self._every, self._tries, self._timeout = after_s, every_s, tries, timeout_s
        self._seen: dict[int, tuple[int, float]] = {}  # agent -> (its newest run's begin, since)
        self._asked: dict[tuple[int, int], tuple[int, float]] = {}  # (agent, begin) -> (n, when)
        self._next = 0.0
        self.queries = 0  # gets sent

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:  # a Zenoh thread: only queue it
            self._deliver(reply.ok)

    def check(self, now: float) -> None:
        if now < self._next:
            return
        self._next = now + 0.25
        begin, _ = self._asm.held()
        for i, b in enumerate(int(b) for b in begin):
            if b == 0:  # held from step 0 on, without a hole (or nothing yet)
                self._seen.pop(i, None)
                continue
            seen, since = self._seen.setdefault(i, (b, now))
            if seen != b:
                self._seen[i] = (b, now)
                continue
            n, when = self._asked.get((i, b), (0, -math.inf))
            if now - since < self._after or n >= self._tries or now - when < self._every:
                continue
            self._asked[(i, b)] = (n + 1, now)
            self.queries += 1
            gone = int((~self._asm.have[:b, i]).sum())
            _say(
                f"monitor: agent {i}: {gone} steps missing before step {b}, which it holds; "
                f"asking its telemetry cache again ({n + 1} of {self._tries})"
            )
            self._session.get(
                keys.telemetry_cache(self._run, i),
                self._on_reply,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                accept_replies=zenoh.ReplyKeyExpr.ANY,
                timeout=self._timeout,
            )


class _DashboardFeed:
    """Streams the monitor's completed steps to a Rerun sink, a batch at a time."""

    def __init__(self, asm: TraceAssembler, target: Any) -> None:
        from dat_runtime.core import theory
        from dat_runtime.dashboard.sink import RerunSink

        params = asm.params
        x_star = theory.lemma4(params)[-1]
        lemma4_error = float(np.linalg.norm(params.r_star.mean() - x_star))
        self.sink = RerunSink(
            params,
            asm.theory.ratio**params.stages,
            lemma4_error,
            target,
            stage_every=max(1, asm.steps // 100),  # ~100 tensors a run: the live view needs no more
        )
        if self.sink.url:
            _say(f"rerun: open {self.sink.url}")
        self._asm = asm
        self._done = 0

    def update(self, upto: int) -> None:
        """Log steps [done, upto)."""
        a, b = self._done, upto
        if b <= a:
            return
        asm = self._asm
        self.sink.log_steps(
            np.arange(a, b), asm.stages[a:b, :, -1], asm.r[a:b], asm.r_hat[a:b], asm.stages[a:b]
        )
        self.sink.log_network(b - 1, asm.link_counters, asm.link_delivery())
        self._done = b


def _take_payload(asm: TraceAssembler, payload: bytes, agent: int, run_id: int, steps: int) -> int:
    """Decode one telemetry payload that came on agent ``agent``'s key and add it; returns the
    number of new (step, agent) records (0 if invalid: counted as rejected)."""
    try:
        msg = codec.decode(
            payload,
            kind=codec.Kind.TELEMETRY,
            run=run_id,
            sender=agent,
            step=steps // 2,
            window=steps // 2 + 1,  # the batch's first step is in [0, T)
            n=asm.params.stages,
        )
    except CodecError:
        asm.rejected += 1
        return 0
    return asm.add(msg.agent, msg.step, msg.values)


def _take_telemetry(
    asm: TraceAssembler,
    sample: zenoh.Sample,
    run_id: int,
    run: str,
    steps: int,
    started: float,
    tally: _Tally,
) -> Record | None:
    """Take one telemetry sample; returns its journal record if it brought anything new."""
    try:
        agent = keys.agent_of(str(sample.key_expr), run)
    except (CodecError, ConfigError):
        asm.rejected += 1
        return None
    payload = sample.payload.to_bytes()
    fresh = _take_payload(asm, payload, agent, run_id, steps)
    if not fresh:
        return None
    stamp = sample.timestamp
    flags = 0
    if stamp is not None and stamp.get_time().timestamp() < started:
        flags = RECOVERED
        tally.recovered += fresh
    return Record(agent, flags, payload)


def router_main(
    net: Network,
    *,
    announce: bool = False,
    heartbeat: Path | None = None,
    heartbeat_s: float = 1.0,
) -> None:
    """A Zenoh router in this process, until SIGTERM or SIGINT.

    Empty ``net.listen``: the config file's listen endpoints, or ``tcp/127.0.0.1:7447``.
    """
    hb = open_heartbeat(heartbeat, heartbeat_s, role="router")
    hb.waiting(10.0, "the Zenoh session")
    config = make_config(
        mode="router", listen=net.listen, connect=net.connect, config_file=net.config_file
    )
    if not _endpoints(config, "listen/endpoints"):
        config = make_config(
            mode="router",
            listen=["tcp/127.0.0.1:7447"],
            connect=net.connect,
            config_file=net.config_file,
        )
    listening = ", ".join(_endpoints(config, "listen/endpoints"))
    with zenoh_errors(TransportError, f"the router cannot listen on {listening}"):
        session = zenoh.open(config)
    try:
        try:
            if announce:
                _announce("READY")
            _say(f"router listening on {listening}")
            while True:
                hb.step()
                time.sleep(hb.interval_s)
        except Stopped:
            pass
    finally:
        session.close()
