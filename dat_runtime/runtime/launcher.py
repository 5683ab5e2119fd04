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
nothing is left running.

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
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from dat_runtime import config as cfg_mod
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.children import Child, spawn, stop_all, wait_ready
from dat_runtime.runtime.supervision import (
    History,
    MonitorSupervisor,
    add_to_summary,
    fault_summary,
    supervise_agents,
)
from dat_runtime.settings import is_settings_variable
from dat_runtime.testing import free_tcp_ports, loopback

__all__ = ["RESTART_POLICIES", "Launch", "check_policy", "launch"]


@dataclass
class Launch:
    out: Path
    agents_ok: int
    returncodes: dict[str, int]
    elapsed_s: float
    monitor_restarts: int = 0
    faults: dict = field(default_factory=dict)


RESTART_POLICIES = ("never", "on-failure")


def check_policy(restart: str, max_restarts: int) -> None:
    """Raise ConfigError for a restart policy ``launch`` does not know."""
    if restart not in RESTART_POLICIES:
        raise ConfigError(f"--restart {restart!r}: expected one of {', '.join(RESTART_POLICIES)}")
    if max_restarts < 0:
        raise ConfigError(f"--max-restarts {max_restarts}: must be >= 0")


def launch(
    cfg: cfg_mod.Config,
    params: Params,
    out: Path,
    *,
    all_stages: bool = False,
    connect: list[str] | None = None,
    rerun: str = "off",
    extra_env: dict[str, str] | None = None,
    security_dir: Path | None = None,
    monitor_restarts: int = 3,
    restart: str = "never",
    max_restarts: int = 3,
) -> Launch:
    """Run the whole thing; returns when the monitor has written the results.

    ``connect``: further endpoints every process connects to (a router, a sensor gateway).
    ``security_dir``: a ``dat-runtime security init`` directory; every process is then a client
    of its router (no direct links) with its own config and certificate, and ``connect``
    replaces the router endpoints the configs name.
    ``restart``, ``max_restarts``: the supervision policy (module docstring).
    """
    check_policy(restart, max_restarts)
    if restart == "on-failure" and cfg.runtime.restart_wait_s is None:
        # a lockstep agent holds while a neighbour that died is restarted (config.RuntimeConfig)
        runtime = cfg.runtime.model_copy(update={"restart_wait_s": cfg.runtime.timeout_s})
        cfg = cfg.model_copy(update={"runtime": runtime})
    if cfg.runtime.journal_dir is None:  # each agent's journal goes with the results
        runtime = cfg.runtime.model_copy(update={"journal_dir": str(out.resolve())})
        cfg = cfg.model_copy(update={"runtime": runtime})
    out.mkdir(parents=True, exist_ok=True)
    run_cfg = out / "config.json"
    run_cfg.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n")
    n_agents = params.n_agents
    layout = None
    if security_dir is not None:
        from dat_runtime.security import Layout

        layout = Layout(Path(security_dir).resolve())
        layout.check(n_agents)
    ports = free_tcp_ports(n_agents + 1)
    monitor_ep = loopback(ports[0])
    agent_ep = [loopback(p) for p in ports[1:]]
    # the children get their settings from here, not from this process's DAT_* / ZENOH_CONFIG
    env = {k: v for k, v in os.environ.items() if not is_settings_variable(k)}
    env.update(extra_env or {})
    ready_timeout = cfg.runtime.ready_timeout_s

    children: list[Child] = []
    supervisor: MonitorSupervisor | None = None
    t0 = time.monotonic()
    try:
        extra = [arg for ep in connect or () for arg in ("--connect", ep)]
        monitor_args = ["monitor", str(run_cfg), "--out", str(out)]
        if layout is None:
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
        wait_ready([monitor], ready_timeout)
        agent_args = {}
        for i in range(n_agents):
            args = ["agent", str(run_cfg), "--id", str(i)]
            args += ["--announce", "--expect-monitor", *extra]
            if layout is not None:
                args += ["--zenoh-config", str(layout.agent_config(i)), "--zenoh-mode", "client"]
            else:
                args += ["--listen", agent_ep[i]]
                # a direct peer link to the monitor and to every neighbour j < i
                for ep in [monitor_ep] + [agent_ep[j] for j, _ in params.neighbours(i) if j < i]:
                    args += ["--connect", ep]
            agent_args[i] = args
        agents = {i: spawn(f"agent {i}", [*agent_args[i], "--wait-go"], env) for i in agent_args}
        children.extend(agents.values())
        wait_ready(list(agents.values()), ready_timeout)
        # a restarted monitor resumes from its journal and also dials every agent
        resume_args = [a if a != "--overwrite" else "--resume" for a in monitor_args]
        if layout is None:
            resume_args += [arg for ep in agent_ep for arg in ("--connect", ep)]
        supervisor = MonitorSupervisor(
            monitor, lambda: spawn("monitor", resume_args, env), children, monitor_restarts
        )
        epoch = time.time() + 0.2
        for a in agents.values():
            assert a.proc.stdin is not None
            protocol.send_go(a.proc.stdin, epoch)
        # a lockstep run takes at most steps × timeout when every message is late; a realtime one
        # steps × period; beyond that something hangs
        rt = cfg.runtime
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
        )
        failed = [f"agent {i}" for i, c in codes.items() if c != 0]
        try:
            monitor_code = supervisor.wait(timeout=60 + rt.timeout_s + rt.monitor_outage_s)
        except subprocess.TimeoutExpired:
            raise TransportError("the monitor did not finish after the agents") from None
        if monitor_code != 0:
            raise TransportError(f"the monitor exited with status {monitor_code}")
        faults = fault_summary(restart, max_restarts, codes, history, agents)
        add_to_summary(out, faults)
        returncodes = {f"agent {i}": c for i, c in codes.items()} | {"monitor": monitor_code}
        if failed:
            raise TransportError(
                f"{', '.join(failed)} failed (exit status {returncodes[failed[0]]}); "
                f"the results in {out}/ hold the rest of the run"
            )
        elapsed = time.monotonic() - t0
        return Launch(
            out, n_agents - len(failed), returncodes, elapsed, supervisor.restarts, faults
        )
    finally:
        if supervisor is not None:
            supervisor.close()
        stop_all(children)
