"""``dat-runtime monitor``: the service that collects every agent's telemetry and writes the
results directory.

:meth:`Monitor.run` goes through five named steps:

1. :meth:`~Monitor.replay`: open the journal in ``out`` (:mod:`.journal`) and, on ``resume``,
   take in what a crashed predecessor had journaled;
2. :meth:`~Monitor.subscribe`: the agents' liveliness, their telemetry (a zenoh-ext advanced
   subscriber, which also recovers what was missed from the agents' caches), the monitor's own
   token; then ``READY`` for the launcher;
3. :meth:`~Monitor.loop`: take telemetry until every step of every agent is in, the agents are
   all gone and quiet, nothing arrived for ``idle_timeout_s``, or a signal; a complete run then
   repeats its last receipts while the agents wait for them;
4. :meth:`~Monitor.drain`: after a signal, keep taking for a moment what the agents flush as
   they stop; then undeclare;
5. :meth:`~Monitor.write`: ``summary.json`` and ``trace.parquet``, then the last of the dashboard.

Every payload taken in is appended to the journal before the agent is told (the ack on
``dat/<run>/agent/<i>/ack``, :class:`~.monitor_wire.Acks`) that the monitor holds those steps.
From the moment the loop ends, signals are ignored: a Ctrl-C or the launcher's SIGTERM must not
lose the results.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh
import zenoh.ext

from dat_runtime import config as cfg_mod
from dat_runtime.core.params import Params
from dat_runtime.errors import CodecError, ConfigError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.health import open_heartbeat
from dat_runtime.runtime.journal import NAME as JOURNAL_NAME
from dat_runtime.runtime.journal import RECOVERED, Journal, Record, config_digest
from dat_runtime.runtime.journal import START as JOURNAL_START
from dat_runtime.runtime.monitor import Live, TraceAssembler
from dat_runtime.runtime.monitor_wire import (
    Acks,
    Intake,
    Refill,
    Tally,
    take_agent_journals,
    take_payload,
)
from dat_runtime.runtime.protocol import say
from dat_runtime.runtime.session import Network, open_session
from dat_runtime.runtime.signals import NotedSignals, Stopped, ignore_signals
from dat_runtime.transport import codec, keys
from dat_runtime.transport.zenoh_errors import undeclare

__all__ = ["LiveView", "Monitor"]

TICK_S = 0.05
"""The monitor's longest sleep while no telemetry comes: it then sends acks, checks liveliness and
reports progress."""

COALESCE_S = 0.005
"""Woken by telemetry, the monitor waits this long before it takes what came: the agents of a
lockstep run send their batches of the same steps within a few ms, and one wake for all of them
costs less on the cores it shares with the agents than one wake each."""

RESUME_WAIT_S = 5.0
"""A resumed monitor waits at most this long for the agents still running before it subscribes."""

GONE_QUIET_S = 3.0
"""Once the run has reached its end and every agent that was here is gone, the monitor ends after
this long without telemetry."""

LINGER_S = 5.0
"""A complete run's monitor repeats its last receipts this long at most, while agents remain."""

REPORT_EVERY_S = 0.25
"""Progress and the dashboard are updated at most this often."""

STORE_NAME = ".monitor-trace"
"""The directory in ``out`` that holds the trace's file-backed arrays while the monitor runs
(:class:`~.monitor.TraceAssembler`'s ``store``); removed once the results are written."""


class LiveView(Protocol):
    """Something that shows the run as it comes in: the Rerun dashboard
    (:class:`dat_runtime.dashboard.monitor_feed.MonitorFeed`), which the runtime does not import.
    """

    def start(self, asm: TraceAssembler) -> None:
        """The monitor is about to subscribe; ``asm`` will hold the run."""

    def update(self, upto: int) -> None:
        """Steps before ``upto`` are complete from every agent (or, at the end, all there are)."""

    def close(self) -> None:
        """The results are written; finish (may raise ConfigError, which is reported)."""

    def stop(self) -> None:
        """The monitor exits: stop anything the view serves."""


class Monitor:
    """Collects telemetry, journals it, acknowledges it and writes the results (module docstring).

    ``resume``: a monitor restarted after a crash replays the journal it finds in ``out``, then
    recovers what it missed from the agents' telemetry caches (the history of every agent it is
    connected to when it subscribes, for which it first waits up to :data:`RESUME_WAIT_S`, and
    heartbeat-driven recovery of missed samples); a hole in an agent's steps that is still there
    after a second is asked for again from that agent's cache (:class:`~.monitor_wire.Refill`).
    Without ``resume`` the journal starts afresh.

    ``progress``: called with the :class:`~.monitor.Live` figures as the run goes.
    ``dashboard``: a :class:`LiveView`; completed steps are shown in it as they come in.
    ``heartbeat``: write the heartbeat file there every ``heartbeat_s`` seconds (its step: the
    steps complete from every agent).
    """

    def __init__(
        self,
        cfg: cfg_mod.Config,
        params: Params,
        net: Network,
        out: Path,
        *,
        announce: bool = False,
        idle_timeout_s: float = 30.0,
        all_stages: bool = False,
        progress: Callable[[Live], None] | None = None,
        dashboard: LiveView | None = None,
        resume: bool = False,
        heartbeat: Path | None = None,
        heartbeat_s: float = 1.0,
    ) -> None:
        self.cfg, self.net, self.out = cfg, net, out
        self.rt = cfg.runtime
        keys.validate_run(self.rt.run)
        self.steps = cfg.run.steps
        self.asm = TraceAssembler(params, self.steps, store=out / STORE_NAME)
        self.announce, self.idle_timeout_s, self.all_stages = announce, idle_timeout_s, all_stages
        self.resume, self.progress, self.dashboard = resume, progress, dashboard
        self.hb = open_heartbeat(heartbeat, heartbeat_s, role="monitor", steps=self.steps)
        self.run_id = codec.run_id(self.rt.run)
        self.config = cfg.model_dump(mode="json")
        self.tally = Tally()
        self.stopped = False  # by a signal
        self.seen: set[int] = set()  # agents whose liveliness token was seen
        self.alive: set[int] = set()  # agents whose token is there now
        self._view: LiveView | None = None  # the dashboard, once started

    def run(self) -> tuple[TraceAssembler, bool]:
        """Collect, then write the results directory; returns the assembler and whether the run
        was complete."""
        self.replay()
        self.hb.waiting(self.rt.ready_timeout_s, "the Zenoh session")
        try:
            self.session = open_session(
                self.net, self.rt.lease_ms, self.rt.ready_timeout_s, who="monitor"
            )
        except BaseException:
            self.journal.close()
            raise
        try:
            self.subscribe()
            self.loop()
            self.drain()
            self.read_agent_journals()
        except BaseException:
            if self._view is not None:
                self._view.stop()
            raise
        finally:
            self.session.close()
            self.journal.close()
        self.write()
        return self.asm, self.asm.done()

    # -- 1. replay -------------------------------------------------------------------------------

    def replay(self) -> None:
        """Open the journal; on ``resume`` take in its records first."""
        self.started = time.time()  # samples stamped earlier than this come from an agent's cache
        self.intake = Intake(self.asm, self.rt.run, self.started, self.tally)
        journal = self.journal = Journal(
            self.out / JOURNAL_NAME, config_digest(self.config), resume=self.resume
        )
        tally = self.tally
        for rec in journal.records():
            if rec.agent == JOURNAL_START:
                tally.starts += 1
                continue
            fresh = take_payload(self.asm, rec.payload, rec.agent, self.run_id, self.steps)
            tally.from_journal += fresh
            if rec.flags & RECOVERED:
                tally.recovered += fresh
        tally.starts += 1
        journal.append([Record(JOURNAL_START, 0, b"")])
        if self.resume:
            cut = journal.cut_bytes
            torn = f", a torn last record of {cut} bytes cut off" if cut else ""
            say(
                f"monitor: resumed (start {tally.starts}): {tally.from_journal} (step, agent) "
                f"records from the journal{torn}"
            )

    # -- 2. subscribe ----------------------------------------------------------------------------

    def subscribe(self) -> None:
        """Declare the subscribers and the monitor's token; tell the launcher it is ready."""
        session, run = self.session, self.rt.run
        if self.dashboard is not None:
            self.dashboard.start(self.asm)
            self._view = self.dashboard
        self._live = session.liveliness().declare_subscriber(
            keys.all_alive(run), zenoh.handlers.FifoChannel(1024), history=True
        )
        if self.resume:
            self._wait_for_agents()
        # queued by the subscriber's callback: the loop sleeps until telemetry arrives (or a
        # housekeeping tick), it does not poll (a monitor waking every few ms slows the agents it
        # shares the cores with).  A Queue, not a SimpleQueue: with Python 3.11 a signal whose
        # handler returns (as NotedSignals' does) during SimpleQueue.get(timeout) near its end
        # makes it wait for the next put, forever once the agents are gone
        self._inbox: queue.Queue[zenoh.Sample] = queue.Queue()
        self._sub = zenoh.ext.declare_advanced_subscriber(
            session,
            keys.all_telemetry(run),
            self._inbox.put,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=False),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
            subscriber_detection=True,
        )
        self._token = session.liveliness().declare_token(keys.monitor_alive(run))
        # each agent's telemetry key as a resource of this session: Zenoh then routes a sample
        # by the route cached on its resource instead of matching its key against every
        # declaration it knows (thousands with a thousand agents)
        self._kes = [
            session.declare_keyexpr(keys.telemetry(run, i)) for i in range(self.asm.params.n_agents)
        ]
        self.acks = Acks(session, self.journal, self.asm, run, self.run_id)
        self.refill = Refill(session, self.asm, run, self._inbox.put)
        if self.announce:
            protocol.announce_ready()

    def _wait_for_agents(self) -> None:
        """The subscriber's history query reaches the agents it is connected to when it is
        declared: first wait (a little) for the agents that are still there.  (Late publisher
        detection is off: in zenoh 1.10.2 its query for a publisher races the first one, and the
        older part of that publisher's cache can be lost.)"""
        n_agents = self.asm.params.n_agents
        until = time.monotonic() + RESUME_WAIT_S
        while len(self.alive) < n_agents and time.monotonic() < until:
            time.sleep(0.01)
            self._poll_alive()
        if len(self.alive) < n_agents:
            # the history query reaches only these: an absent agent that still publishes is
            # taken from its first live sample on (zenoh-ext starts a new source there), and its
            # earlier steps come from Refill
            say(
                f"monitor: {len(self.alive)} of {n_agents} agents present when subscribing "
                f"(agents {sorted(self.alive)})"
            )

    # -- 3. loop ---------------------------------------------------------------------------------

    def loop(self) -> None:
        """Take telemetry until the run ends (module docstring); a signal ends it at the loop's
        next turn, since raised where it lands it would lose what :meth:`take` had just taken off
        the queue (:class:`~.signals.NotedSignals`).  Signals are ignored from then on."""
        signals = NotedSignals()
        try:
            with signals:
                self._collect(signals)
                if self.asm.done() and signals.name is None:
                    self._linger(signals)
        except Stopped:  # one that came just before the handlers were swapped
            self.stopped = True
        self.stopped = self.stopped or signals.name is not None
        ignore_signals()  # from here on a Ctrl-C or the launcher's SIGTERM must not lose results

    def _collect(self, signals: NotedSignals) -> None:
        asm = self.asm
        # the idle clock starts once an agent is there (agents may be started by hand, later);
        # until then the monitor waits ready_timeout_s as well; and no telemetry can come before
        # a realtime run's common start time, so it never starts before that
        now = time.monotonic()
        not_before = now
        if self.rt.clock == "realtime" and self.rt.start_at is not None:
            not_before = max(now, now + self.rt.start_at - time.time())
        self._last_data = max(not_before, now + (0.0 if self.seen else self.rt.ready_timeout_s))
        self._gone_at: float | None = None  # when the last agent's token vanished (_over)
        last_report = 0.0
        idle = False
        while not asm.done() and signals.name is None:
            got = self.take(TICK_S if idle else 0.0)  # idle: sleep until telemetry, or a tick
            idle = not got
            first = not self.seen
            self._poll_alive()
            now = time.monotonic()
            if got or (first and self.seen):
                self._last_data = max(now, not_before)
            elif self._over(now):
                break
            self.acks.send(now)
            self.refill.check(now)
            self.hb.step(asm.complete_upto() + 1)
            if now - last_report > REPORT_EVERY_S:
                self._report()
                last_report = now

    def _over(self, now: float) -> bool:
        """Whether an incomplete run is over: nothing arrived for ``idle_timeout_s``, or the run
        has reached its end (an agent sent its last step), every agent that was here is gone,
        and nothing has arrived since the last of them went for :data:`GONE_QUIET_S`.

        Agents that all vanish before any of them has finished are not taken for the end
        sooner than ``idle_timeout_s``: their tokens also vanish when this monitor's link is cut
        and it learns so only late (at its lease, or once the link is back), and they come back
        seconds later, after the session has caught up.  A client without its router (the router
        restarts, this host's link is down) waits for the agents from then on as at its start:
        ``seen`` starts again empty, and the quiet time starts ``max(ready_timeout_s, timeout_s)``
        after the loss of the router (a client waits that long for its router at its start, and
        lockstep agents hold for theirs up to ``timeout_s``), not at once: a router restart that
        takes longer than ``idle_timeout_s`` must not end the run while the agents wait for it."""
        if not (self.seen and not self.alive):
            self._gone_at = None
            return now - self._last_data > self.idle_timeout_s
        if self._cut_off():
            self.seen.clear()
            wait = max(self.rt.ready_timeout_s, self.rt.timeout_s)
            self._last_data, self._gone_at = now + wait, None
            return False
        if self._gone_at is None:
            self._gone_at = now
        quiet = now - max(self._last_data, self._gone_at)
        ended = len(self.asm.have) == self.steps and bool(self.asm.have[-1].any())
        return (ended and quiet > GONE_QUIET_S) or now - self._last_data > self.idle_timeout_s

    def _cut_off(self) -> bool:
        """Whether this client session has no router now."""
        return self.net.mode == "client" and not self.session.info.routers_zid()

    def _linger(self, signals: NotedSignals) -> None:
        """The agents wait for the receipt of their last steps: repeat it until they are gone (or
        :data:`LINGER_S`)."""
        self.acks.send(time.monotonic(), force=True)
        end = time.monotonic() + LINGER_S
        while self.alive and time.monotonic() < end and signals.name is None:
            time.sleep(0.01)
            self._poll_alive()
            self.acks.send(time.monotonic())

    def take(self, wait: float = 0.0) -> bool:
        """Move the queued telemetry into the assembler and the journal; with ``wait``, first wait
        up to that long for some.  Returns whether anything new came."""
        inbox = self._inbox
        try:
            samples = [inbox.get(timeout=wait)] if wait > 0 else []
        except queue.Empty:
            return False
        if samples:
            time.sleep(COALESCE_S)  # the other agents' batches of these steps are coming
        samples += [inbox.get_nowait() for _ in range(inbox.qsize())]  # the one consumer
        take = self.intake.take
        batch = []
        for sample in samples:
            rec = take(sample)
            if rec is not None:
                batch.append(rec)
        self.journal.append(batch)
        return bool(batch)

    def _poll_alive(self) -> None:
        while (tok := self._live.try_recv()) is not None:
            try:
                j = keys.agent_of(str(tok.key_expr), self.rt.run)
            except (CodecError, ConfigError):
                continue
            if tok.kind == zenoh.SampleKind.PUT:
                self.alive.add(j)
                self.seen.add(j)
            else:
                self.alive.discard(j)

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(self.asm.live())
        if self._view is not None:
            self._view.update(self.asm.complete_upto() + 1)

    # -- 4. drain --------------------------------------------------------------------------------

    def drain(self) -> None:
        """Take what is still queued, then undeclare.  After a signal, first keep taking for a
        moment: the agents flush their last telemetry batch as they stop."""
        if self.stopped:
            quiet_until = time.monotonic() + 1.0
            while time.monotonic() < quiet_until and not self.asm.done():
                if self.take():
                    quiet_until = max(quiet_until, time.monotonic() + 0.3)
                else:
                    time.sleep(0.005)
        self.take()
        undeclare(self._token, self._live, self._sub)

    def read_agent_journals(self) -> None:
        """Take in what the agents' journals (``runtime.journal_dir``, when this monitor can read
        it) hold and the run still lacks: the steps of an agent killed and not restarted."""
        where = self.rt.journal_dir
        if not where or self.asm.done() or not Path(where).is_dir():
            return
        before = int(self.asm.have.sum())
        records = take_agent_journals(
            self.asm, Path(where), self.rt.run, self.cfg.run.seed, cfg_mod.telemetry_batch(self.cfg)
        )
        self.journal.append(records)
        got = int(self.asm.have.sum()) - before
        self.tally.from_agent_journals += got
        if got:
            say(f"monitor: {got} (step, agent) records taken from the agents' journals")

    # -- 5. write --------------------------------------------------------------------------------

    def write(self) -> None:
        """Write the results directory, then (once they are safe) the rest of the dashboard."""
        asm, tally = self.asm, self.tally
        if self.progress is not None:
            self.progress(asm.live())
        self.hb.waiting(60.0, "the results to be written")
        asm.write(
            self.out,
            config=self.config,
            source={
                "source": "run",
                "mode": "full",
                "trials": 1,
                "steps": self.steps,
                "seed": self.cfg.run.seed,
                "clock": self.rt.clock,
                "complete": asm.done(),
                "interrupted": self.stopped,
                "recovery": {
                    "monitor_starts": tally.starts,
                    "records_from_journal": tally.from_journal,
                    "records_recovered": tally.recovered,
                    "cache_queries": self.refill.queries,
                    "records_from_agent_journals": tally.from_agent_journals,
                    "telemetry_cache_batches": cfg_mod.telemetry_cache_batches(self.cfg),
                },
            },
            all_stages=self.all_stages,
        )
        asm.discard()  # the results are safe: the trace's scratch files go
        view = self._view
        if view is not None:  # after the results are safe: the dashboard can only fail on its own
            try:
                have = asm.have.any(axis=1)
                view.update(int(np.flatnonzero(have)[-1]) + 1 if have.any() else 0)
                view.close()
            except ConfigError as err:
                say(f"monitor: {err}")
            finally:
                view.stop()  # a served viewer lives as long as the monitor
        self.hb.done(asm.complete_upto() + 1)
