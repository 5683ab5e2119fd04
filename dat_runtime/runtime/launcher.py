"""``dat-runtime run``: N agent processes and the monitor on one host, started, run and stopped.

Every child is a fresh interpreter (:mod:`subprocess`; never ``fork`` after Zenoh is loaded).  The
monitor listens on one loopback port and each agent on its own; agent i connects to the monitor and
to its neighbours j < i, so every graph link is a direct peer link and no router is needed.  The
sequence:

1. the monitor starts and prints ``READY`` once it subscribes to the telemetry;
2. the agents start; each prints ``READY`` once its neighbours and the monitor are matched;
3. the launcher writes ``GO <epoch>`` to every agent (the realtime clock's common start);
4. the agents run their steps, wait for the monitor's receipt of their telemetry, print
   ``RESULT <json>`` and exit; the monitor writes the results directory and exits.

The lines are written and read by :mod:`dat_runtime.runtime.protocol` on both sides; the children
are started and stopped by :mod:`dat_runtime.runtime.children`, supervised by
:mod:`dat_runtime.runtime.supervision`.

A monitor that dies during the run (killed, crashed: a non-zero exit) is started again, up to
``monitor_restarts`` times, with ``--resume``: it replays its journal and recovers what it missed
from the agents' telemetry caches (:class:`~.supervision.MonitorSupervisor`).  The agents do not
wait for it.

On Ctrl-C, a child's failure or a time-out every child is stopped (SIGTERM, then SIGKILL), so
nothing is left running, within :func:`~.children.stop_bound` of the grace.  While children run,
SIGTERM, SIGINT and SIGHUP are only noted, and the launcher's loops raise
:class:`~dat_runtime.runtime.signals.Stopped` between their calls: a signal handler that raises
inside a :class:`subprocess.Popen` method leaves that Popen unable ever to reap its process
(:mod:`~dat_runtime.runtime.children`).

Supervision (``restart``, like dora's ``restart_policy``): with ``"on-failure"`` an agent process
that ends with a non-zero status (killed, crashed) while other agents still run is started again,
at most ``max_restarts`` times per agent, with ``--rejoin``: it joins at the current step with
fresh state.  Its neighbours meanwhile take it for gone (liveliness); under the lockstep clock they
hold for it up to ``runtime.restart_wait_s`` (``timeout_s`` unless set), so the run stays
together, realtime ones go on.  With ``"never"`` a failed agent stays down, the run goes on
without it, and ``run`` reports the failure at the end.
The launcher adds a ``faults`` section to ``summary.json``: per agent the exit statuses of the
processes that failed, the restarts, the step the last one rejoined at, whether it finished, and
how its neighbours' transports saw it (``gone``, ``back``, ``recovered`` and ``lost`` summed over
the links from it).

A fault plan (the config's ``[[faults]]``, docs/faults.md) is carried out by an
:class:`~.fault_plan.Injector` from the common start on; the agents of such a run write heartbeat
files (their steps) to a temporary directory, and ``faults`` then also lists each fault injected
and what was observed of it.  ``router=True`` (``run --router``) starts a router first and makes
every process its client, so that a plan can restart it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from dat_runtime import config as cfg_mod
from dat_runtime import results
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.children import (
    KILL_WAIT_S,
    Child,
    spawn,
    stop_all,
    stop_bound,
    wait_ready,
)
from dat_runtime.runtime.fault_plan import CLOSE_WAIT_S as INJECTOR_CLOSE_S
from dat_runtime.runtime.fault_plan import (
    HEARTBEAT_S,
    Injector,
    Progress,
    Targets,
    check_plan,
    heartbeat_path,
)
from dat_runtime.runtime.relay import Relay
from dat_runtime.runtime.signals import NotedSignals, Stopped
from dat_runtime.runtime.supervision import (
    CLOSE_WAIT_S,
    History,
    MonitorSupervisor,
    PlanRun,
    add_to_summary,
    fault_summary,
    supervise_agents,
)
from dat_runtime.settings import is_settings_variable
from dat_runtime.transport.ids import process_slices, span
from dat_runtime.transport.loopback import free_tcp_ports, loopback

__all__ = [
    "MONITOR_RESTARTS",
    "RESTART_POLICIES",
    "STOP_GRACE_S",
    "Launch",
    "check_policy",
    "launch",
    "signals_noted",
    "stop_path_bound",
]

STOP_GRACE_S = 5.0
"""The children's grace between SIGTERM and SIGKILL when the run stops (:func:`.stop_all`)."""


def stop_path_bound() -> float:
    """The longest the launcher's stop path takes once it begins: the fault injector's close,
    the monitor supervisor's, then :func:`.stop_all` with :data:`STOP_GRACE_S`."""
    return INJECTOR_CLOSE_S + CLOSE_WAIT_S + stop_bound(STOP_GRACE_S)


@dataclass
class Launch:
    out: Path
    agents_ok: int
    returncodes: dict[str, int]
    elapsed_s: float
    monitor_restarts: int = 0
    faults: dict = field(default_factory=dict)


RESTART_POLICIES = ("never", "on-failure")

MONITOR_RESTARTS = 3
"""How many times a monitor that fails is started again (with ``--resume``)."""


def check_policy(restart: str, max_restarts: int) -> None:
    """Raise ConfigError for a restart policy ``launch`` does not know."""
    if restart not in RESTART_POLICIES:
        raise ConfigError(f"--restart {restart!r}: expected one of {', '.join(RESTART_POLICIES)}")
    if max_restarts < 0:
        raise ConfigError(f"--max-restarts {max_restarts}: must be >= 0")


def _no_check() -> None:
    pass


@contextmanager
def signals_noted() -> Iterator[Callable[[], None]]:
    """Inside, SIGTERM, SIGINT and SIGHUP are only noted; yields a ``check()`` that raises
    :class:`Stopped` once one was.  Off the main thread (where Python runs no signal handler)
    the check never raises."""
    if threading.current_thread() is not threading.main_thread():
        yield _no_check
        return
    with NotedSignals() as noted:

        def check() -> None:
            if noted.name is not None:
                raise Stopped(noted.name)

        yield check


def launch(
    cfg: cfg_mod.Config,
    params: Params,
    out: Path,
    *,
    overwrite: bool = False,
    all_stages: bool = False,
    connect: list[str] | None = None,
    rerun: str = "off",
    extra_env: dict[str, str] | None = None,
    security_dir: Path | None = None,
    monitor_restarts: int = MONITOR_RESTARTS,
    restart: str = "never",
    max_restarts: int = 3,
    router: bool = False,
) -> Launch:
    """Run the whole thing; returns when the monitor has written the results.

    ``connect``: further endpoints every process connects to (a router, a sensor gateway).
    ``security_dir``: a ``dat-runtime security init`` directory; every process is then a client
    of its router (no direct links) with its own config and certificate, and ``connect``
    replaces the router endpoints the configs name.
    ``restart``, ``max_restarts``: the supervision policy (module docstring).
    ``router``: start a router too and make every process its client (no direct links), which
    a fault plan may restart.  ``cfg.faults``: the fault plan carried out (docs/faults.md).
    ``overwrite``: ``out`` may hold an earlier run's results.

    A policy, fault plan or ``out`` it cannot use is refused (:class:`ConfigError`) before it
    starts anything or writes into ``out``.

    Raises :class:`Stopped` on SIGTERM, SIGINT or SIGHUP, once every child is stopped.
    """
    with signals_noted() as check:
        return _launch(
            cfg,
            params,
            out,
            check,
            overwrite=overwrite,
            all_stages=all_stages,
            connect=connect,
            rerun=rerun,
            extra_env=extra_env,
            security_dir=security_dir,
            monitor_restarts=monitor_restarts,
            restart=restart,
            max_restarts=max_restarts,
            router=router,
        )


def _launch(
    cfg: cfg_mod.Config,
    params: Params,
    out: Path,
    check: Callable[[], None],
    *,
    overwrite: bool,
    all_stages: bool,
    connect: list[str] | None,
    rerun: str,
    extra_env: dict[str, str] | None,
    security_dir: Path | None,
    monitor_restarts: int,
    restart: str,
    max_restarts: int,
    router: bool,
) -> Launch:
    check_policy(restart, max_restarts)
    check_plan(
        cfg,
        restart=restart,
        max_restarts=max_restarts,
        monitor_restarts=monitor_restarts,
        router=router,
        security=security_dir is not None,
    )
    # an agent a cut-agent fault cuts off reaches the router through a relay of this process's
    cut_off = sorted({f.agent for f in cfg.faults if isinstance(f, cfg_mod.CutAgent)})
    if (restart == "on-failure" or cut_off) and cfg.runtime.restart_wait_s is None:
        # a lockstep agent holds while a neighbour that died is restarted, or one cut off is
        # away (config.RuntimeConfig)
        runtime = cfg.runtime.model_copy(update={"restart_wait_s": cfg.runtime.timeout_s})
        cfg = cfg.model_copy(update={"runtime": runtime})
    if cfg.runtime.journal_dir is None:  # each agent's journal goes with the results
        runtime = cfg.runtime.model_copy(update={"journal_dir": str(out.resolve())})
        cfg = cfg.model_copy(update={"runtime": runtime})
    results.prepare_dir(out, overwrite)
    run_cfg = out / "config.json"
    run_cfg.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n")
    n_agents = params.n_agents
    layout = None
    if security_dir is not None:
        from dat_runtime.security import Layout

        layout = Layout(Path(security_dir).resolve())
        layout.check(n_agents)
    # the agent processes, each keyed by its first agent: one agent each, or slices of them
    hosts = {ids[0]: ids for ids in process_slices(cfg.runtime.agents_per_process, n_agents)}
    if layout is not None and len(hosts) < n_agents:
        raise ConfigError("--security-dir: every agent has its own identity, one per process")
    ports = free_tcp_ports(len(hosts) + 2)
    monitor_ep = loopback(ports[0])
    agent_ep = {i: loopback(p) for i, p in zip(hosts, ports[1:-1], strict=True)}
    router_args = ["router", "--listen", loopback(ports[-1]), "--announce"]
    # through the run's own router: every process is its client
    client = ["--zenoh-mode", "client", "--connect", loopback(ports[-1])] if router else []
    relays: dict[int, Relay] = {}
    # the children get their settings from here, not from this process's DAT_* / ZENOH_CONFIG
    env = {k: v for k, v in os.environ.items() if not is_settings_variable(k)}
    env.update(extra_env or {})
    ready_timeout = cfg.runtime.ready_timeout_s

    children: list[Child] = []
    supervisor: MonitorSupervisor | None = None
    injector: Injector | None = None
    stopping = threading.Event()
    beats = Path(tempfile.mkdtemp(prefix="dat-run-heartbeats-")) if cfg.faults else None
    t0 = time.monotonic()
    try:
        for i in cut_off:
            relays[i] = Relay(("127.0.0.1", ports[-1]), name=f"relay-agent-{i}")
        extra = [arg for ep in connect or () for arg in ("--connect", ep)]
        routers = []
        if router:
            routers.append(spawn("router", router_args, env))
            children.append(routers[-1])
            wait_ready(routers, ready_timeout, check)
        monitor_args = ["monitor", str(run_cfg), "--out", str(out)]
        if router:
            monitor_args += client
        elif layout is None:
            monitor_args += ["--listen", monitor_ep]
        else:
            monitor_args += [
                "--zenoh-config",
                str(layout.monitor_config()),
                "--zenoh-mode",
                "client",
            ]
        monitor_args += ["--announce", "--overwrite", *extra]
        if all_stages:
            monitor_args.append("--all-stages")
        if rerun != "off":
            monitor_args += ["--rerun", rerun]
        monitor = spawn("monitor", monitor_args, env)
        children.append(monitor)
        wait_ready([monitor], ready_timeout, check)
        agent_args = {}
        host_of = {j: i for i, ids in hosts.items() for j in ids}
        for i, ids in hosts.items():
            who = ["--id", str(i)] if len(ids) == 1 else ["--ids", span(ids)]
            args = ["agent", str(run_cfg), *who]
            args += ["--announce", "--expect-monitor", *extra]
            if beats is not None:
                args += ["--heartbeat", str(heartbeat_path(beats, i))]
                args += ["--heartbeat-s", str(HEARTBEAT_S)]
            if i in relays:
                args += ["--zenoh-mode", "client", "--connect", relays[i].endpoint]
            elif router:
                args += client
            elif layout is not None:
                args += ["--zenoh-config", str(layout.agent_config(i)), "--zenoh-mode", "client"]
            else:
                args += ["--listen", agent_ep[i]]
                # a direct peer link to the monitor and to every process hosting a neighbour j < i
                lower = {host_of[j] for a in ids for j, _ in params.neighbours(a)} - {i}
                for ep in [monitor_ep] + [agent_ep[h] for h in sorted(lower) if h < i]:
                    args += ["--connect", ep]
            agent_args[i] = args
        agents = {i: spawn(f"agent {i}", [*agent_args[i], "--wait-go"], env) for i in agent_args}
        children.extend(agents.values())
        wait_ready(list(agents.values()), ready_timeout, check)
        # a restarted monitor resumes from its journal and also dials every agent
        resume_args = [a if a != "--overwrite" else "--resume" for a in monitor_args]
        if layout is None and not router:
            resume_args += [arg for ep in agent_ep.values() for arg in ("--connect", ep)]
        supervisor = MonitorSupervisor(
            monitor, lambda: spawn("monitor", resume_args, env), children, monitor_restarts
        )
        epoch = time.time() + 0.2
        for a in agents.values():
            assert a.proc.stdin is not None
            protocol.send_go(a.proc.stdin, epoch)
        rt = cfg.runtime
        if beats is not None:

            def restart_router(down_s: float) -> None:
                # on the injector's thread: SIGKILL, down_s later the same port again
                routers[-1].proc.kill()
                routers[-1].proc.wait(KILL_WAIT_S)
                if stopping.wait(down_s):  # the run is being stopped: no new child
                    return
                routers.append(spawn("router", router_args, env))
                children.append(routers[-1])
                wait_ready(routers[-1:], ready_timeout)

            targets = Targets(
                agents, lambda: supervisor.child, restart_router if router else None, relays
            )
            progress = Progress(beats, n_agents)
            injector = Injector(
                list(cfg.faults),
                targets,
                progress,
                epoch=epoch,
                clock=rt.clock,
                period_s=rt.period_ms / 1000.0,
            )
        # a lockstep run takes at most steps × timeout when every message is late; a realtime one
        # steps × period; beyond that something hangs
        per_step = rt.timeout_s if rt.clock == "lockstep" else rt.period_ms / 1000.0
        limit = 120.0 + cfg.run.steps * per_step + rt.monitor_outage_s
        rejoin = ["--rejoin", "--set", f"runtime.start_at={epoch!r}"]
        history = {i: History() for i in agents}
        codes = supervise_agents(
            agents,
            history,
            lambda i: spawn(f"agent {i}", [*agent_args[i], *rejoin], env),
            children,
            restart=restart,
            max_restarts=max_restarts,
            limit=limit,
            check=check,
        )
        if injector is not None:
            injector.finish()
        failed = [f"agent {i}" for i, c in codes.items() if c != 0]
        try:
            monitor_code = supervisor.wait(60 + rt.timeout_s + rt.monitor_outage_s, check)
        except subprocess.TimeoutExpired:
            raise TransportError("the monitor did not finish after the agents") from None
        if monitor_code != 0:
            raise TransportError(f"the monitor exited with status {monitor_code}")
        plan = None
        if injector is not None:
            records = injector.close()
            not_injected = [
                {"fault": k, "kind": cfg.faults[k].kind, "reason": "the run ended before it"}
                for k in injector.pending
            ]
            plan = PlanRun(records, not_injected, injector.progress, params, out)
        faults = fault_summary(restart, max_restarts, codes, history, agents, plan=plan)
        add_to_summary(out, faults)
        returncodes = {f"agent {i}": c for i, c in codes.items()} | {"monitor": monitor_code}
        if failed:
            raise TransportError(
                f"{', '.join(failed)} failed (exit status {returncodes[failed[0]]}); "
                f"the results in {out}/ hold the rest of the run"
            )
        elapsed = time.monotonic() - t0
        return Launch(
            out,
            n_agents - sum(len(hosts[i]) for i in codes if codes[i]),
            returncodes,
            elapsed,
            supervisor.restarts,
            faults,
        )
    finally:
        stopping.set()
        if injector is not None:
            injector.close()
        if supervisor is not None:
            supervisor.close()
        stop_all(children, STOP_GRACE_S)
        for relay in relays.values():
            relay.close()
        if beats is not None:
            shutil.rmtree(beats, ignore_errors=True)
