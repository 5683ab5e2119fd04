"""Keeping a run's processes going, and the record of it: the monitor is started again with
``--resume`` when it fails (:class:`MonitorSupervisor`), failed agents are restarted by the policy
(:func:`supervise_agents`), and ``summary.json`` gets the ``faults`` section
(:func:`fault_summary`, :func:`add_to_summary`).  The policies are described in
:mod:`dat_runtime.runtime.launcher`.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import theory
from dat_runtime.core.params import Params
from dat_runtime.errors import TransportError
from dat_runtime.runtime.children import Child

__all__ = [
    "CLOSE_WAIT_S",
    "History",
    "MonitorSupervisor",
    "PlanRun",
    "TrackingErrors",
    "add_to_summary",
    "fault_summary",
    "supervise_agents",
]


CLOSE_WAIT_S = 5.0
"""How long :meth:`MonitorSupervisor.close` waits for its thread (a restart under way)."""


def _no_check() -> None:
    pass


class MonitorSupervisor:
    """Starts the monitor again, with ``--resume``, whenever it exits with a non-zero status (at
    most ``limit`` times), by ``respawn()``.  ``children`` gets every monitor started, for
    :func:`~dat_runtime.runtime.children.stop_all`."""

    def __init__(
        self,
        first: Child,
        respawn: Callable[[], Child],
        children: list[Child],
        limit: int,
    ) -> None:
        self.child, self.restarts = first, 0
        self._respawn, self._children, self._limit = respawn, children, limit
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
                self.child = self._respawn()
                self._children.append(self.child)

    def wait(self, timeout: float, check: Callable[[], None] = _no_check) -> int:
        """The exit status of the last monitor, once no restart follows; TimeoutExpired after
        ``timeout`` seconds.  ``check()`` is called between polls (it raises to stop waiting)."""
        end = time.monotonic() + timeout
        while True:
            check()
            with self._lock:
                code = self.child.proc.poll()
                if code is not None and not self._restart_needed():
                    return code
            if time.monotonic() > end:
                raise subprocess.TimeoutExpired("monitor", timeout)
            time.sleep(0.05)

    def close(self) -> None:
        """No restart from now on; returns within :data:`CLOSE_WAIT_S`."""
        with self._lock:
            self._closed.set()
        self._thread.join(CLOSE_WAIT_S)


@dataclass
class History:
    """What happened to one agent's processes."""

    exits: list[int] = field(default_factory=list)  # statuses of the processes that failed
    restarts: int = 0


def supervise_agents(
    agents: dict[int, Child],
    history: dict[int, History],
    respawn: Callable[[int], Child],
    children: list[Child],
    *,
    restart: str,
    max_restarts: int,
    limit: float,
    check: Callable[[], None] = _no_check,
) -> dict[int, int]:
    """Wait for every agent to end, restarting failed ones per the policy; {agent: last status}.
    ``check()`` is called once a round (it raises to stop waiting)."""
    end = time.monotonic() + limit
    codes: dict[int, int] = {}
    while len(codes) < len(agents):
        check()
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


def fault_summary(
    restart: str,
    max_restarts: int,
    codes: dict[int, int],
    history: dict[int, History],
    agents: dict[int, Child],
    *,
    plan: PlanRun | None = None,
) -> dict:
    """The ``faults`` section of ``summary.json``: per agent its failures, restarts and rejoin
    and how its neighbours saw it; with a fault plan (``plan``), ``injected``: each fault carried
    out and what was observed of it, and ``not_injected``: the plan's faults the run ended
    before (docs/faults.md)."""
    for i in history:  # every agent has ended: its RESULT line is read once its stdout ends
        agents[i].drain(5.0)
    results = {i: agents[i].result() or {} for i in history}
    errors = plan.errors() if plan is not None else None
    per_agent = []
    for i in sorted(history):
        h = history[i]
        # how the neighbours' transports saw agent i (those that finished and reported)
        seen = [r["links"][str(i)] for r in results.values() if str(i) in r.get("links", {})]
        rejoined = results[i].get("start") if h.restarts else None
        entry = {
            "agent": i,
            "failures": len(h.exits),
            "exit_statuses": h.exits,
            "restarts": h.restarts,
            "rejoined_at": rejoined,
            "finished": codes[i] == 0,
            "steps_run_by_last_process": results[i].get("steps"),
            **{
                f"neighbours_saw_{k}": sum(c[k] for c in seen)
                for k in ("gone", "back", "recovered", "lost")
            },
        }
        if errors is not None and rejoined is not None:
            entry |= errors.after(rejoined, [i], "rejoin")
        per_agent.append(entry)
    seen = sum(a["failures"] for a in per_agent)
    survived = sum(a["failures"] for a in per_agent if a["finished"])
    summary: dict = {
        "restart_policy": restart,
        "max_restarts": max_restarts,
        "agent_failures": seen,
        "agent_failures_survived": survived,
        "per_agent": per_agent,
    }
    if plan is not None:
        observe = plan.observe
        summary["injected"] = [observe(rec, per_agent, results, errors) for rec in plan.records]
        summary["not_injected"] = plan.not_injected
    return summary


UNDER_BOUND_WINDOW = 50
"""Steps over which a tracking error is averaged before it is compared with the bound."""


@dataclass
class TrackingErrors:
    """Each agent's tracking error |x_i^n(k) − r̄(k)| over the trace (NaN where it has no
    record) and the bound of theor:conv it is compared with."""

    error: NDArray[np.float64]  # (steps, agents)
    bound: float

    @classmethod
    def read(cls, out: Path, params: Params) -> TrackingErrors | None:
        from dat_runtime.results import read_trace

        try:
            table = read_trace(out)
        except (OSError, ValueError):
            return None
        n = params.n_agents
        x = table.column("x").to_numpy().reshape(-1, n)
        r = table.column("r").to_numpy().reshape(-1, n)
        have = np.isfinite(r)
        with np.errstate(invalid="ignore"):  # a step no agent recorded: NaN
            r_bar = np.where(have, r, 0.0).sum(axis=1, keepdims=True) / have.sum(
                axis=1, keepdims=True
            )
        bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
        return cls(np.abs(x - r_bar), bound)

    def after(self, step: int | None, agents: list[int], what: str) -> dict:
        """``error_at_<what>``: the largest error of ``agents`` at ``step``; and
        ``steps_until_under_bound``: how many steps after it the largest error, averaged over
        :data:`UNDER_BOUND_WINDOW` steps, is first under the bound (None: not within the run)."""
        if step is None or not 0 <= step < len(self.error):
            return {f"error_at_{what}": None, "steps_until_under_bound": None}
        sub = self.error[step:, agents]
        e = np.where(np.isnan(sub), -np.inf, sub).max(axis=1)  # NaN only where all are NaN
        e[e == -np.inf] = np.nan
        at = float(e[0]) if np.isfinite(e[0]) else None
        w = UNDER_BOUND_WINDOW
        under = None
        if len(e) >= w:
            means = np.convolve(np.nan_to_num(e, nan=np.inf), np.ones(w) / w, mode="valid")
            hits = np.flatnonzero(means < self.bound)
            under = int(hits[0]) if hits.size else None
        return {f"error_at_{what}": at, "steps_until_under_bound": under}


@dataclass
class PlanRun:
    """What the launcher knows of a fault plan it carried out: the injector's records, the
    agents' progress (their heartbeats), the graph and the results directory."""

    records: list[dict]
    not_injected: list[dict]
    progress: Any  # fault_plan.Progress
    params: Params
    out: Path

    def errors(self) -> TrackingErrors | None:
        return TrackingErrors.read(self.out, self.params)

    def observe(
        self,
        rec: dict,
        per_agent: list[dict],
        results: dict[int, dict],
        errors: TrackingErrors | None,
    ) -> dict:
        """``rec`` with ``observed``: how long the neighbours waited, the messages lost, the
        error when the fault ended and the steps until it was under the bound again."""
        rec = dict(rec)
        start, end = rec.pop("injected_time"), rec.pop("ended_time", None)
        agent = rec.get("agent")
        if "skipped" in rec or "error" in rec:
            return rec
        observed: dict = {}
        if agent is not None:
            watched = [j for j, _ in self.params.neighbours(agent)]
            a = per_agent[agent]
            observed["messages_lost"] = a["neighbours_saw_lost"]
        else:
            watched = list(range(self.params.n_agents))
            observed["messages_lost"] = sum(r.get("lost", 0) for r in results.values())
        if rec["kind"] == "kill-agent":
            back = self.progress.back_after(agent, start, rec.get("pid"))
            end = back if back is not None else start
            ended_step, what = per_agent[agent]["rejoined_at"], "rejoin"
        elif rec["kind"] == "kill-monitor":
            end, ended_step, what = start, rec["injected_at_step"], "fault"
        else:  # stop-agent, cut-agent, restart-router: it ended at the SIGCONT, heal, router
            ended_step, what = rec.get("ended_at_step"), "fault_end"
        end = start if end is None else end
        observed["neighbours_waited_s"] = {
            str(j): round(self.progress.longest_wait(j, start, end), 3) for j in watched
        }
        if errors is not None:
            observed |= errors.after(ended_step, [agent] if agent is not None else watched, what)
        rec["observed"] = observed
        return rec


def add_to_summary(out: Path, faults: dict) -> None:
    path = out / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return  # the monitor wrote nothing: there is nothing to add to
    summary["faults"] = faults
    path.write_text(json.dumps(summary, indent=2) + "\n")
