"""The three long-running processes: an agent, the monitor and a router (DESIGN §4).

Each is started on its own (``dat-runtime agent|monitor|router``) or by the launcher
(``dat-runtime run``).  With ``announce=True`` a process prints one protocol line on stdout when
it is ready (``READY``) and, for agents, then waits for ``GO <epoch>`` on stdin, so a launcher can
start every agent at once on a common epoch.  Everything meant for people goes to stderr.

SIGTERM and SIGINT end a process cleanly: the Zenoh session is closed (no exit hang, NOTES.md), the
monitor still writes what it has.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from dat_runtime import config as cfg_mod
from dat_runtime.core.agent import AgentCore
from dat_runtime.core.params import Mode, Params
from dat_runtime.errors import CodecError, ConfigError, TransportError
from dat_runtime.runtime.agent import AgentResult, run_agent
from dat_runtime.runtime.clock import Clock, Lockstep, Realtime
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.sensor import ExternalSensor, SimulatedSensor
from dat_runtime.transport import codec, keys
from dat_runtime.transport.shim import FaultShim, GilbertElliott
from dat_runtime.transport.zenoh_transport import Mode as ZMode
from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

__all__ = ["Network", "Stopped", "agent_main", "monitor_main", "router_main", "on_signals"]


class Stopped(Exception):
    """SIGTERM or SIGINT arrived."""


def ignore_signals() -> None:
    """From now on SIGTERM, SIGINT and SIGHUP are ignored (used while writing results)."""
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)


def on_signals(*, die_with_parent: bool = False) -> None:
    """Turn SIGTERM, SIGINT and SIGHUP into :class:`Stopped` in the main thread.

    ``die_with_parent``: ask Linux to send SIGTERM when the parent (a launcher) dies, even by
    SIGKILL, so a launched process is never left behind.
    """

    def handler(signum: int, frame: Any) -> None:
        raise Stopped(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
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
    """Where a process's Zenoh session listens and connects."""

    mode: ZMode = "peer"
    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    config_file: str | None = None

    def zenoh_config(self, lease_ms: int | None = None) -> zenoh.Config:
        return make_config(
            mode=self.mode,
            listen=self.listen,
            connect=self.connect,
            config_file=self.config_file,
            lease_ms=lease_ms,
        )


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


def _clock(rt: cfg_mod.RuntimeConfig, epoch: float | None) -> Clock:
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
    cfg: cfg_mod.Config,
    params: Params,
    agent_id: int,
    net: Network,
    *,
    announce: bool = False,
    wait_go: bool = False,
    expect_monitor: bool = False,
    mode: Mode = Mode.FULL,
    rejoin: bool = False,
) -> AgentResult:
    """Run one agent to the end of the run (or until a signal); returns what it did.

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
    rt = cfg.runtime
    keys.validate_run(rt.run)
    neighbours = params.neighbours(agent_id)
    external = rt.sensor == "external"
    transport = ZenohTransport.open(
        net.zenoh_config(rt.lease_ms),
        run=rt.run,
        agent=agent_id,
        neighbours=[j for j, _ in neighbours],
        n=params.stages,
        timeout=rt.timeout_s,
        measurements=external,
        hold_when_cut_off=net.mode == "client",
        rejoin=rejoin,
    )
    feed = _ExternalFeed(transport) if external else None
    try:
        start = 0
        if rejoin:
            epoch = None if rt.clock == "lockstep" else rt.start_at
            clock = _clock(rt, epoch)
            start = _rejoin_step(transport, rt, clock, cfg.run.steps)
        else:
            transport.wait_ready(rt.ready_timeout_s)
        if expect_monitor:
            transport.wait_telemetry_ready(rt.ready_timeout_s)
        if announce:
            _announce("READY")
        if not rejoin:
            clock = _clock(rt, _wait_go() if wait_go else None)
        burst = rt.burst and GilbertElliott(**rt.burst.model_dump())
        shim = FaultShim(
            transport,
            seed=cfg.run.seed,
            drop_prob=dict(neighbours),
            model=params.drop_model,
            latency=rt.latency,
            burst=burst,
        )
        if feed is not None:
            sensor = feed
        else:
            sensor = SimulatedSensor(params, agent_id, cfg.run.seed)
            for m in range(start):  # the simulated world went on while this agent was down
                sensor.read(m)
                sensor.advance(m)
        result = run_agent(
            AgentCore(params, agent_id, mode, kalman=rt.kalman),
            shim,
            clock,
            sensor,
            cfg.run.steps,
            telemetry_every=rt.telemetry_every,
            start=start,
        )
        links = {str(j): c.as_dict() for j, c in shim.counters().items()}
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


def _rejoin_step(
    transport: ZenohTransport, rt: cfg_mod.RuntimeConfig, clock: Clock, steps: int
) -> int:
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
) -> tuple[TraceAssembler, bool]:
    """Collect telemetry until every step of every agent is in, the agents are all gone and quiet,
    nothing arrived for ``idle_timeout_s``, or a signal; write the results directory.

    ``dashboard``: a :class:`dat_runtime.dashboard.sink.RerunSink` target; completed steps are
    streamed to it as they come in.  Returns the assembler and whether the run was complete.
    """
    rt = cfg.runtime
    keys.validate_run(rt.run)
    steps = cfg.run.steps
    asm = TraceAssembler(params, steps)

    def cut_off(session: zenoh.Session) -> bool:
        # a client without its router sees every agent vanish (a router restart): not the end
        return net.mode == "client" and not session.info.routers_zid()

    run_id = codec.run_id(rt.run)
    feed: _DashboardFeed | None = None
    session = zenoh.open(net.zenoh_config(rt.lease_ms))
    stopped = False
    try:
        if dashboard is not None:
            feed = _DashboardFeed(asm, dashboard)
        sub = session.declare_subscriber(
            keys.all_telemetry(rt.run), zenoh.handlers.FifoChannel(65536)
        )
        live = session.liveliness().declare_subscriber(
            keys.all_alive(rt.run), zenoh.handlers.FifoChannel(1024), history=True
        )
        if announce:
            _announce("READY")
        seen: set[int] = set()
        alive: set[int] = set()
        # the idle clock starts once an agent is there (agents may be started by hand, later);
        # until then the monitor waits ready_timeout_s as well
        last_data = time.monotonic() + rt.ready_timeout_s
        last_report = 0.0
        try:
            while not asm.done():
                got = False
                while (sample := sub.try_recv()) is not None:
                    got = True
                    _take_telemetry(asm, sample, run_id, rt.run, steps)
                while (tok := live.try_recv()) is not None:
                    try:
                        j = keys.agent_of(str(tok.key_expr), rt.run)
                    except (CodecError, ConfigError):
                        continue
                    if tok.kind == zenoh.SampleKind.PUT:
                        if not seen:
                            last_data = time.monotonic()
                        alive.add(j)
                        seen.add(j)
                    else:
                        alive.discard(j)
                now = time.monotonic()
                if got:
                    last_data = now
                elif seen and not alive and now - last_data > 3.0 and not cut_off(session):
                    break  # every agent that was here is gone, and nothing more is arriving
                elif now - last_data > idle_timeout_s:
                    break
                else:
                    time.sleep(0.002)
                if now - last_report > 0.25:
                    if progress is not None:
                        progress(asm.live())
                    if feed is not None:
                        feed.update(asm.complete_upto() + 1)
                    last_report = now
        except Stopped:
            stopped = True
        ignore_signals()  # from here on a Ctrl-C or the launcher's SIGTERM must not lose results
        if stopped:
            # the agents flush their last telemetry batch as they stop: keep draining a moment
            quiet_until = time.monotonic() + 1.0
            while time.monotonic() < quiet_until and not asm.done():
                if (sample := sub.try_recv()) is not None:
                    _take_telemetry(asm, sample, run_id, rt.run, steps)
                    quiet_until = max(quiet_until, time.monotonic() + 0.3)
                else:
                    time.sleep(0.005)
        while (sample := sub.try_recv()) is not None:
            _take_telemetry(asm, sample, run_id, rt.run, steps)
    except BaseException:
        if feed is not None:
            feed.sink.stop_viewer()
        raise
    finally:
        session.close()
    if progress is not None:
        progress(asm.live())
    asm.write(
        out,
        config=cfg.model_dump(mode="json"),
        source={
            "source": "run",
            "mode": "full",
            "trials": 1,
            "steps": steps,
            "seed": cfg.run.seed,
            "clock": rt.clock,
            "complete": asm.done(),
            "interrupted": stopped,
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
    return asm, asm.done()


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


def _take_telemetry(
    asm: TraceAssembler, sample: zenoh.Sample, run_id: int, run: str, steps: int
) -> None:
    try:
        agent = keys.agent_of(str(sample.key_expr), run)
        msg = codec.decode(
            sample.payload.to_bytes(),
            kind=codec.Kind.TELEMETRY,
            run=run_id,
            sender=agent,
            step=steps // 2,
            window=steps // 2 + 1,  # the batch's first step is in [0, T)
            n=asm.params.stages,
        )
    except (CodecError, ConfigError):
        asm.rejected += 1
        return
    asm.add(msg.agent, msg.step, msg.values)


def router_main(net: Network, *, announce: bool = False) -> None:
    """A Zenoh router in this process, until SIGTERM or SIGINT."""
    session = zenoh.open(
        make_config(
            mode="router", listen=net.listen, connect=net.connect, config_file=net.config_file
        )
    )
    try:
        try:
            if announce:
                _announce("READY")
            _say(f"router listening on {', '.join(net.listen) or 'the default endpoints'}")
            while True:
                time.sleep(3600)
        except Stopped:
            pass
    finally:
        session.close()
