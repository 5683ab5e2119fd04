"""A run's fault plan (the config's ``[[faults]]``; docs/faults.md), carried out by the launcher.

- :func:`check_plan`: whether the launcher can carry the plan out in the run asked for (the
  restart policies, a router of its own, this host); ConfigError before anything starts.
- :class:`Progress`: each agent's step, read from the heartbeat files the agents write
  (``--heartbeat``) every :data:`HEARTBEAT_S`; the times its step advanced are kept, which is
  how long a neighbour waited is measured.
- :class:`Injector`: a thread that carries out each fault when its step (the step of the agent
  it targets, or of the run: the furthest agent's) or its time (seconds after the common start)
  comes, and records what was injected and when.

The injector only sends signals, starts a router and cuts and heals the relays of the agents a
``cut-agent`` cuts (:mod:`~dat_runtime.runtime.relay`): the restarts that follow a kill are the
supervisors' (:mod:`~dat_runtime.runtime.supervision`), which see a killed process as any
failed one.  A router it starts again is started from its thread, and a launched process asks
for SIGTERM when the thread that started it ends (``PR_SET_PDEATHSIG``): so the thread lives
until the run's results are written (:meth:`Injector.finish` ends the injecting, then
:meth:`Injector.close` the thread).
"""

from __future__ import annotations

import itertools
import json
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dat_runtime import config as cfg_mod
from dat_runtime.errors import ConfigError, DatError
from dat_runtime.runtime.children import Child
from dat_runtime.runtime.relay import Relay

__all__ = [
    "CLOSE_WAIT_S",
    "HEARTBEAT_S",
    "Injector",
    "Progress",
    "Targets",
    "check_plan",
    "describe",
    "heartbeat_path",
]

HEARTBEAT_S = 0.05
"""How often an agent of a run with a fault plan writes its heartbeat (its step) while it runs:
the resolution of a plan's ``at_step`` under the lockstep clock and of the waits measured."""

_TICK_S = 0.01

_Lasting = cfg_mod.StopAgent | cfg_mod.CutAgent  # a fault with an end, ``for_s`` later

CLOSE_WAIT_S = 5.0
"""How long :meth:`Injector.close` waits for its thread (a router restart under way)."""


def describe(f: cfg_mod.FaultConfig) -> str:
    """One fault in a few words, for messages: ``stop-agent agent 1``."""
    agent = getattr(f, "agent", None)
    return f.kind if agent is None else f"{f.kind} agent {agent}"


def check_plan(
    cfg: cfg_mod.Config,
    *,
    restart: str,
    max_restarts: int,
    monitor_restarts: int,
    router: bool,
    security: bool,
) -> None:
    """ConfigError (one line naming the fault) unless ``run`` can carry out ``cfg.faults``."""
    if cfg.faults and cfg.runtime.agents_per_process != 1:
        raise ConfigError(
            "[[faults]]: a fault plan runs with one agent per process "
            f"(runtime.agents_per_process is {cfg.runtime.agents_per_process!r})"
        )
    kills: dict[int, int] = {}
    monitor_kills = 0
    for i, f in enumerate(cfg.faults):
        where = f"faults[{i}] ({describe(f)})"
        if isinstance(f, cfg_mod.CutAgent) and not router:
            raise ConfigError(
                f"{where}: needs a router that run starts (--router): the agent's one link, to "
                "the router, then goes through a relay that the cut stalls; without it the "
                "agents are linked directly"
            )
        if isinstance(f, cfg_mod.KillAgent):
            if restart != "on-failure":
                raise ConfigError(
                    f"{where}: needs --restart on-failure (with --restart {restart} a killed "
                    "agent stays down and the run fails)"
                )
            kills[f.agent] = kills.get(f.agent, 0) + 1
            if kills[f.agent] > max_restarts:
                raise ConfigError(
                    f"{where}: agent {f.agent} is killed {kills[f.agent]} times but "
                    f"--max-restarts is {max_restarts}"
                )
        if isinstance(f, cfg_mod.KillMonitor):
            monitor_kills += 1
            if monitor_kills > monitor_restarts:
                raise ConfigError(
                    f"{where}: the monitor is killed {monitor_kills} times but it is started "
                    f"again at most {monitor_restarts} times"
                )
        if isinstance(f, cfg_mod.RestartRouter) and not router:
            raise ConfigError(
                f"{where}: needs a router that run starts (--router); without it the agents "
                "are linked directly"
            )
    if router and security:
        raise ConfigError("--router: a secured run (--security-dir) uses the router of its layout")


def heartbeat_path(directory: Path, agent: int) -> Path:
    """Where agent ``agent`` of a run with a fault plan writes its heartbeat."""
    return directory / f"agent-{agent}.json"


@dataclass
class Progress:
    """Each agent's step, from its heartbeat file; ``advances[i]``: (time.time(), step, pid) at
    each step change seen."""

    directory: Path
    n_agents: int
    advances: dict[int, list[tuple[float, int, int]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.advances = {i: [] for i in range(self.n_agents)}

    def sample(self) -> None:
        now = time.time()
        for i in range(self.n_agents):
            try:
                beat = json.loads(heartbeat_path(self.directory, i).read_text())
            except (OSError, ValueError):  # not written yet (the file is replaced atomically)
                continue
            step = beat.get("step")
            if beat.get("phase") != "running" or not isinstance(step, int):
                continue
            seen = self.advances[i]
            if not seen or seen[-1][1] != step or seen[-1][2] != beat.get("pid"):
                seen.append((now, step, int(beat.get("pid", 0))))

    def step(self, agent: int) -> int | None:
        """The last step agent ``agent`` was seen at."""
        seen = self.advances[agent]
        return seen[-1][1] if seen else None

    def run_step(self) -> int | None:
        """The furthest step of any agent."""
        steps = [s for i in range(self.n_agents) if (s := self.step(i)) is not None]
        return max(steps) if steps else None

    def back_after(self, agent: int, t: float, pid: int | None) -> float | None:
        """When agent ``agent`` was first seen advancing after ``t`` (in a process other than
        ``pid`` when given: a restarted one)."""
        for when, _, p in self.advances[agent]:
            if when > t and (pid is None or p != pid):
                return when
        return None

    def longest_wait(self, agent: int, start: float, end: float) -> float:
        """The longest time agent ``agent``'s step did not advance, among the intervals between
        two advances that overlap [start, end] (resolution: :data:`HEARTBEAT_S`)."""
        times = [when for when, _, _ in self.advances[agent]]
        longest = 0.0
        for a, b in itertools.pairwise(times):
            if b >= start and a <= end:
                longest = max(longest, b - a)
        return longest


@dataclass
class Targets:
    """Where the injector finds the run's processes: the agents' children (the supervisor puts
    a restarted one in place), the current monitor, and how the router is restarted."""

    agents: dict[int, Child]
    monitor: Callable[[], Child]
    restart_router: Callable[[float], None] | None = None
    relays: dict[int, Relay] = field(default_factory=dict)  # of the agents a cut-agent cuts


class Injector:
    """Carries out ``plan`` from the common start ``epoch`` (Unix time) on a thread of its own;
    ``records``: one dict per fault carried out (module docstring; docs/faults.md)."""

    def __init__(
        self,
        plan: list[cfg_mod.FaultConfig],
        targets: Targets,
        progress: Progress,
        *,
        epoch: float,
        clock: str,
        period_s: float,
    ) -> None:
        self.plan, self.targets, self.progress = plan, targets, progress
        self.epoch, self.clock, self.period_s = epoch, clock, period_s
        self.records: list[dict[str, Any]] = []
        self._pending = list(range(len(plan)))
        # the stops and cuts under way: (when it ends, the fault, its record)
        self._stopped: list[tuple[float, _Lasting, dict[str, Any]]] = []
        self._closed = threading.Event()
        self._finished = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="fault-injector", daemon=True)
        self._thread.start()

    # -- when
    def _due(self, f: cfg_mod.FaultConfig, now: float) -> bool:
        if f.at_s is not None:
            return now >= self.epoch + f.at_s
        assert f.at_step is not None
        if self.clock == "realtime":  # step k starts at epoch + k periods
            return now >= self.epoch + f.at_step * self.period_s
        agent = getattr(f, "agent", None)
        step = self.progress.run_step() if agent is None else self.progress.step(agent)
        return step is not None and step >= f.at_step

    def _loop(self) -> None:
        while not self._closed.wait(_TICK_S):
            self.progress.sample()
            now = time.time()
            due = [] if self._finished.is_set() else self._pending
            for k in [k for k in due if self._due(self.plan[k], now)]:
                self._pending.remove(k)
                try:
                    rec = self._inject(k, now)
                except DatError as err:  # a router that did not come back
                    rec = self._record(k, now) | {"error": str(err)}
                self.records.append(rec)
            for item in [s for s in self._stopped if s[0] <= now]:
                self._stopped.remove(item)
                self._resume(item[1], item[2])

    # -- what
    def _record(self, k: int, now: float) -> dict[str, Any]:
        f = self.plan[k]
        planned = {"at_step": f.at_step} if f.at_step is not None else {"at_s": f.at_s}
        agent = getattr(f, "agent", None)
        step = self.progress.run_step() if agent is None else self.progress.step(agent)
        return {
            "fault": k,
            "kind": f.kind,
            **({"agent": agent} if agent is not None else {}),
            "planned": planned,
            "injected_at_s": round(now - self.epoch, 4),
            "injected_at_step": step,
            "injected_time": now,
        }

    def _inject(self, k: int, now: float) -> dict[str, Any]:
        f = self.plan[k]
        rec = self._record(k, now)
        if isinstance(f, cfg_mod.KillAgent | cfg_mod.StopAgent):
            child = self.targets.agents[f.agent]
            rec["pid"] = child.proc.pid
            if child.proc.poll() is not None:
                rec["skipped"] = "the agent's process had ended"
                return rec
            if isinstance(f, cfg_mod.KillAgent):
                child.proc.send_signal(signal.SIGKILL)
            else:
                child.proc.send_signal(signal.SIGSTOP)
                self._stopped.append((now + f.for_s, f, rec))
        elif isinstance(f, cfg_mod.CutAgent):
            rec["pid"] = self.targets.agents[f.agent].proc.pid
            self.targets.relays[f.agent].cut()  # check_plan: run made the relay
            self._stopped.append((now + f.for_s, f, rec))
        elif isinstance(f, cfg_mod.KillMonitor):
            child = self.targets.monitor()
            rec["pid"] = child.proc.pid
            if child.proc.poll() is not None:
                rec["skipped"] = "the monitor's process had ended"
                return rec
            child.proc.send_signal(signal.SIGKILL)
        elif isinstance(f, cfg_mod.RestartRouter):
            assert self.targets.restart_router is not None  # check_plan
            self.targets.restart_router(f.down_s)
            back = time.time()
            rec["ended_at_s"] = round(back - self.epoch, 4)
            rec["ended_time"] = back
            rec["ended_at_step"] = self.progress.run_step()
        return rec

    def _resume(self, f: _Lasting, rec: dict[str, Any]) -> None:
        """The end of a stop (SIGCONT) or of a cut (the relay heals)."""
        agent = f.agent
        if isinstance(f, cfg_mod.CutAgent):
            self.targets.relays[agent].heal()
        else:
            child = self.targets.agents[agent]
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGCONT)
        now = time.time()
        rec["ended_at_s"] = round(now - self.epoch, 4)
        rec["ended_time"] = now
        rec["ended_at_step"] = self.progress.step(agent)

    def finish(self) -> None:
        """Inject nothing more (the agents are done); an agent still stopped is still continued
        when its time comes, and one still cut off healed."""
        self._finished.set()

    def close(self) -> list[dict[str, Any]]:
        """Stop carrying out the plan (what is still pending is not injected); an agent still
        stopped is continued, one cut off healed.  Returns within :data:`CLOSE_WAIT_S` the
        records, in the order the faults were injected."""
        self._finished.set()
        self._closed.set()
        self._thread.join(CLOSE_WAIT_S)
        for _, f, rec in self._stopped:
            self._resume(f, rec)
        self._stopped.clear()
        return self.records

    @property
    def pending(self) -> list[int]:
        """The faults of the plan not carried out (yet)."""
        return list(self._pending)
