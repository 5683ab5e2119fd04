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

The lines are written and read by :mod:`dat_runtime.runtime.protocol` on both sides.

A monitor that dies during the run (killed, crashed: a non-zero exit) is started again, up to
``monitor_restarts`` times, with ``--resume``: it replays its journal and recovers what it missed
from the agents' telemetry caches (:class:`_MonitorSupervisor`).  The agents do not wait for it.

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
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from dat_runtime import config as cfg_mod
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.runtime import protocol
from dat_runtime.settings import is_settings_variable
from dat_runtime.testing import free_tcp_ports, loopback

__all__ = ["RESTART_POLICIES", "Launch", "check_policy", "launch"]


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen[str]
    ready: threading.Event = field(default_factory=threading.Event)
    lines: list[str] = field(default_factory=list)

    def pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.strip()
            self.lines.append(line)
            if protocol.is_ready(line):
                self.ready.set()

    def result(self) -> dict | None:
        """The agent's closing ``RESULT`` report, if it printed one."""
        return protocol.last_result(self.lines)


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


def _python() -> list[str]:
    return [sys.executable, "-m", "dat_runtime"]


def _spawn(name: str, args: list[str], env: dict[str, str]) -> _Child:
    proc = subprocess.Popen(
        _python() + args,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=False,
        # stay in the launcher's session: autogroup scheduling (Linux's default) shares the cores
        # between sessions, and a session of its own per process slows the lockstep hand-offs;
        # a terminal's Ctrl-C then reaches every child too, and each stops cleanly on its own
    )
    child = _Child(name, proc)
    threading.Thread(target=child.pump, name=f"pump-{name}", daemon=True).start()
    return child


def _stop_all(children: list[_Child], grace_s: float = 5.0) -> None:
    """Stop the agents first (they flush their last telemetry), then the monitor (it writes)."""
    agents = [c for c in children if c.name != "monitor"]
    monitors = [c for c in children if c.name == "monitor"]
    for group, grace in ((agents, grace_s), (monitors, grace_s + 10.0)):
        for c in group:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace
        for c in group:
            try:
                c.proc.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()


def _wait_ready(children: list[_Child], timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    for c in children:
        while not c.ready.wait(0.05):
            if c.proc.poll() is not None:
                raise TransportError(
                    f"{c.name} exited with status {c.proc.returncode} while starting"
                )
            if time.monotonic() > end:
                raise TransportError(f"{c.name} was not ready after {timeout_s:g} s")


class _MonitorSupervisor:
    """Starts the monitor again, with ``--resume``, whenever it exits with a non-zero status (at
    most ``limit`` times).  ``children`` gets every monitor started, for :func:`_stop_all`."""

    def __init__(
        self,
        first: _Child,
        args: list[str],
        env: dict[str, str],
        children: list[_Child],
        limit: int,
    ) -> None:
        self.child, self.restarts = first, 0
        self._args, self._env, self._children, self._limit = args, env, children, limit
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="monitor-supervisor", daemon=True)
        self._thread.start()

    def _restart_needed(self) -> bool:
        code = self.child.proc.poll()
        return code is not None and code != 0 and self.restarts < self._limit

    def _watch(self) -> None:
        while not self._closed.wait(0.05):
            with self._lock:
                if self._closed.is_set() or not self._restart_needed():
                    continue
                code = self.child.proc.returncode
                self.restarts += 1
                sys.stderr.write(
                    f"launcher: the monitor exited with status {code}; restarting it "
                    f"({self.restarts} of {self._limit})\n"
                )
                self.child = _spawn("monitor", self._args, self._env)
                self._children.append(self.child)

    def wait(self, timeout: float) -> int:
        """The exit status of the last monitor, once no restart follows; TimeoutExpired after
        ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                code = self.child.proc.poll()
                if code is not None and not self._restart_needed():
                    return code
            if time.monotonic() > end:
                raise subprocess.TimeoutExpired("monitor", timeout)
            time.sleep(0.05)

    def close(self) -> None:
        with self._lock:
            self._closed.set()
        self._thread.join(5)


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

    children: list[_Child] = []
    supervisor: _MonitorSupervisor | None = None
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
        monitor = _spawn("monitor", monitor_args, env)
        children.append(monitor)
        _wait_ready([monitor], ready_timeout)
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
        agents = {i: _spawn(f"agent {i}", [*agent_args[i], "--wait-go"], env) for i in agent_args}
        children.extend(agents.values())
        _wait_ready(list(agents.values()), ready_timeout)
        # a restarted monitor resumes from its journal and also dials every agent
        resume_args = [a if a != "--overwrite" else "--resume" for a in monitor_args]
        if layout is None:
            resume_args += [arg for ep in agent_ep for arg in ("--connect", ep)]
        supervisor = _MonitorSupervisor(monitor, resume_args, env, children, monitor_restarts)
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
        history = {i: _History() for i in agents}
        codes = _supervise(
            agents,
            history,
            lambda i: _spawn(f"agent {i}", [*agent_args[i], *rejoin], env),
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
        faults = _fault_summary(restart, max_restarts, codes, history, agents)
        _add_to_summary(out, faults)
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
        _stop_all(children)


@dataclass
class _History:
    """What happened to one agent's processes."""

    exits: list[int] = field(default_factory=list)  # statuses of the processes that failed
    restarts: int = 0


def _supervise(
    agents: dict[int, _Child],
    history: dict[int, _History],
    respawn,
    children: list[_Child],
    *,
    restart: str,
    max_restarts: int,
    limit: float,
) -> dict[int, int]:
    """Wait for every agent to end, restarting failed ones per the policy; {agent: last status}."""
    end = time.monotonic() + limit
    codes: dict[int, int] = {}
    while len(codes) < len(agents):
        for i, child in list(agents.items()):
            if i in codes or (rc := child.proc.poll()) is None:
                continue
            if rc == 0:
                codes[i] = 0
                continue
            h = history[i]
            h.exits.append(rc)
            others = any(j not in codes and agents[j].proc.poll() is None for j in agents if j != i)
            if restart == "on-failure" and h.restarts < max_restarts and others:
                h.restarts += 1
                sys.stderr.write(
                    f"launcher: agent {i} ended with status {rc}; restart {h.restarts} of "
                    f"{max_restarts}\n"
                )
                agents[i] = respawn(i)
                children.append(agents[i])
            else:
                codes[i] = rc
        if time.monotonic() > end:
            raise TransportError(f"the agents did not finish within {limit:.0f} s")
        time.sleep(0.1)  # a restart 0.1 s later changes nothing; the launcher shares the cores
    return codes


def _fault_summary(
    restart: str,
    max_restarts: int,
    codes: dict[int, int],
    history: dict[int, _History],
    agents: dict[int, _Child],
) -> dict:
    results = {i: agents[i].result() or {} for i in history}
    per_agent = []
    for i in sorted(history):
        h = history[i]
        # how the neighbours' transports saw agent i (those that finished and reported)
        seen = [r["links"][str(i)] for r in results.values() if str(i) in r.get("links", {})]
        per_agent.append(
            {
                "agent": i,
                "failures": len(h.exits),
                "exit_statuses": h.exits,
                "restarts": h.restarts,
                "rejoined_at": results[i].get("start") if h.restarts else None,
                "finished": codes[i] == 0,
                "steps_run_by_last_process": results[i].get("steps"),
                **{
                    f"neighbours_saw_{k}": sum(c[k] for c in seen)
                    for k in ("gone", "back", "recovered", "lost")
                },
            }
        )
    seen = sum(a["failures"] for a in per_agent)
    survived = sum(a["failures"] for a in per_agent if a["finished"])
    return {
        "restart_policy": restart,
        "max_restarts": max_restarts,
        "agent_failures": seen,
        "agent_failures_survived": survived,
        "per_agent": per_agent,
    }


def _add_to_summary(out: Path, faults: dict) -> None:
    path = out / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return  # the monitor wrote nothing: there is nothing to add to
    summary["faults"] = faults
    path.write_text(json.dumps(summary, indent=2) + "\n")
