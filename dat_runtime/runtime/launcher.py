"""``dat-runtime run``: N agent processes and the monitor on one host, started, run and stopped.

Every child is a fresh interpreter (:mod:`subprocess`; never ``fork`` after Zenoh is loaded).  The
monitor listens on one loopback port and each agent on its own; agent i connects to the monitor and
to its neighbours j < i, so every graph link is a direct peer link and no router is needed.  The
sequence:

1. the monitor starts and prints ``READY`` once it subscribes to the telemetry;
2. the agents start; each prints ``READY`` once its neighbours and the monitor are matched;
3. the launcher writes ``GO <epoch>`` to every agent (the realtime clock's common start);
4. the agents run their steps, wait for the monitor's receipt of their telemetry and exit; the
   monitor writes the results directory and exits.

A monitor that dies during the run (killed, crashed: a non-zero exit) is started again, up to
``monitor_restarts`` times, with ``--resume``: it replays its journal and recovers what it missed
from the agents' telemetry caches (:class:`_MonitorSupervisor`).  The agents do not wait for it.

On Ctrl-C, a child's failure or a time-out every child is stopped (SIGTERM, then SIGKILL), so
nothing is left running.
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
from dat_runtime.errors import TransportError
from dat_runtime.settings import is_settings_variable
from dat_runtime.transport.zenoh_transport import free_tcp_ports, loopback

__all__ = ["Launch", "launch"]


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
            if line == "READY":
                self.ready.set()


@dataclass
class Launch:
    out: Path
    agents_ok: int
    returncodes: dict[str, int]
    elapsed_s: float
    monitor_restarts: int = 0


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
        # stay in the launcher's session: with autogroup scheduling (Linux's default) a session of
        # its own per process costs the lockstep hand-offs ~25% (measured, 16 agents, 2 cores);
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
) -> Launch:
    """Run the whole thing; returns when the monitor has written the results.

    ``connect``: further endpoints every process connects to (a router, a sensor gateway).
    ``security_dir``: a ``dat-runtime security init`` directory; every process is then a client
    of its router (no direct links) with its own config and certificate, and ``connect``
    replaces the router endpoints the configs name.
    """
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
        agents = []
        for i in range(n_agents):
            args = ["agent", str(run_cfg), "--id", str(i)]
            args += ["--announce", "--wait-go", "--expect-monitor", *extra]
            if layout is not None:
                args += ["--zenoh-config", str(layout.agent_config(i)), "--zenoh-mode", "client"]
            else:
                args += ["--listen", agent_ep[i]]
                # a direct peer link to the monitor and to every neighbour j < i
                for ep in [monitor_ep] + [agent_ep[j] for j, _ in params.neighbours(i) if j < i]:
                    args += ["--connect", ep]
            agents.append(_spawn(f"agent {i}", args, env))
        children.extend(agents)
        _wait_ready(agents, ready_timeout)
        # a restarted monitor resumes from its journal and also dials every agent
        resume_args = [a if a != "--overwrite" else "--resume" for a in monitor_args]
        resume_args += [arg for ep in agent_ep for arg in ("--connect", ep)]
        supervisor = _MonitorSupervisor(monitor, resume_args, env, children, monitor_restarts)
        epoch = time.time() + 0.2
        for a in agents:
            assert a.proc.stdin is not None
            a.proc.stdin.write(f"GO {epoch!r}\n")
            a.proc.stdin.flush()
        codes: dict[str, int] = {}
        # a lockstep run takes at most steps × timeout when every message is late; a realtime one
        # steps × period; beyond that something hangs
        rt = cfg.runtime
        per_step = rt.timeout_s if rt.clock == "lockstep" else rt.period_ms / 1000.0
        limit = 120.0 + cfg.run.steps * per_step + rt.monitor_outage_s
        end = time.monotonic() + limit
        for a in agents:
            try:
                codes[a.name] = a.proc.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise TransportError(f"{a.name} did not finish within {limit:.0f} s") from None
        failed = [n for n, c in codes.items() if c != 0]
        try:
            codes["monitor"] = supervisor.wait(timeout=60 + rt.timeout_s + rt.monitor_outage_s)
        except subprocess.TimeoutExpired:
            raise TransportError("the monitor did not finish after the agents") from None
        if codes["monitor"] != 0:
            raise TransportError(f"the monitor exited with status {codes['monitor']}")
        if failed:
            raise TransportError(f"{', '.join(failed)} failed (exit status {codes[failed[0]]})")
        elapsed = time.monotonic() - t0
        return Launch(out, n_agents - len(failed), codes, elapsed, supervisor.restarts)
    finally:
        if supervisor is not None:
            supervisor.close()
        _stop_all(children)
