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

from dat_runtime.errors import TransportError
from dat_runtime.runtime.children import Child

__all__ = [
    "CLOSE_WAIT_S",
    "History",
    "MonitorSupervisor",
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
) -> dict:
    for i in history:  # every agent has ended: its RESULT line is read once its stdout ends
        agents[i].drain(5.0)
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


def add_to_summary(out: Path, faults: dict) -> None:
    path = out / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return  # the monitor wrote nothing: there is nothing to add to
    summary["faults"] = faults
    path.write_text(json.dumps(summary, indent=2) + "\n")
