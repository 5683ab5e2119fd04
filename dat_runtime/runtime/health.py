"""Heartbeat files: a long-running process proves its loop is advancing (container health checks).

An agent, the monitor or a router given a heartbeat path writes, from its own main loop, a small
JSON file (replaced atomically) at most every ``interval_s`` seconds::

    {"role": "agent", "id": 2, "pid": 7, "phase": "running", "step": 130, "steps": 1000,
     "time": 1765560000.1, "fresh_until": 1765560016.1}

``fresh_until`` is the writer's own promise: the next write comes before then, unless the loop is
stuck.  While the loop runs it is ``time + interval_s + step_bound_s + GRACE_S``, where
``step_bound_s`` is the longest a step may legitimately take (lockstep: ``runtime.timeout_s``, after
which a silent neighbour counts as lost; realtime: the period).  Before the loop, during a bounded
wait (connecting to a router, waiting for the neighbours or the realtime epoch) the phase is
``waiting`` and ``fresh_until`` is the end of that wait plus ``GRACE_S``.  A finished process
writes ``done``.

:func:`check` reads the file and says whether it is fresh; ``dat-runtime health`` exits 0 when it
is and 1 (with the reason) when it is not, which is what Docker's ``HEALTHCHECK`` and a Kubernetes
exec probe expect.  Writing a file once a second costs nothing next to a step; the loop only
compares ``time.monotonic()`` with the next due time.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dat_runtime.errors import ConfigError

__all__ = ["GRACE_S", "Heartbeat", "Health", "NullHeartbeat", "check", "open_heartbeat"]

GRACE_S = 5.0
"""Slack for a loaded machine (scheduling, a garbage collection, a slow disk)."""


class Heartbeat:
    """Writes the heartbeat file of one process (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        *,
        role: str,
        ident: int | None = None,
        steps: int | None = None,
        interval_s: float = 1.0,
        step_bound_s: float = 0.0,
    ) -> None:
        if not interval_s > 0 or not math.isfinite(interval_s):
            raise ConfigError(f"--heartbeat-s {interval_s}: must be a finite number of seconds > 0")
        self.path = Path(path)
        self.interval_s = float(interval_s)
        self.step_bound_s = float(step_bound_s)
        self._base: dict[str, Any] = {"role": role, "id": ident, "pid": os.getpid()}
        if steps is not None:
            self._base["steps"] = int(steps)
        self._due = 0.0  # time.monotonic() of the next write while running
        self._written = False
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")

    def _write(self, phase: str, step: int | None, fresh_for_s: float, **extra: Any) -> None:
        now = time.time()
        data = {
            **self._base,
            "phase": phase,
            "step": step,
            "time": now,
            "fresh_until": now + fresh_for_s,
            **extra,
        }
        try:
            self._tmp.write_text(json.dumps(data) + "\n")
            os.replace(self._tmp, self.path)  # readers never see half a file
        except OSError as err:
            if not self._written:  # a bad path is refused up front ...
                raise ConfigError(f"heartbeat {self.path}: cannot write: {err.strerror}") from None
            return  # ... later, a full disk must not stop the run: the file just goes stale
        self._written = True

    def waiting(self, for_s: float, what: str = "waiting") -> None:
        """A bounded wait of at most ``for_s`` seconds starts now (phase ``waiting``)."""
        self._write("waiting", None, for_s + GRACE_S, waiting_for=what)
        self._due = 0.0  # the loop's first step writes at once

    def step(self, done: int | None = None) -> None:
        """Called by the loop after each step (``done`` steps are done); writes when due."""
        now = time.monotonic()
        if now >= self._due:
            self._due = now + self.interval_s
            self._write("running", done, self.interval_s + self.step_bound_s + GRACE_S)

    def done(self, step: int | None = None) -> None:
        """The process finished its work (it exits next)."""
        self._write("done", step, GRACE_S)


class NullHeartbeat:
    """The heartbeat of a process started without a heartbeat path: it writes nothing."""

    interval_s = 3600.0
    """A loop that only waits for a signal may sleep this long between (no) writes."""

    def waiting(self, for_s: float, what: str = "waiting") -> None:
        pass

    def step(self, done: int | None = None) -> None:
        pass

    def done(self, step: int | None = None) -> None:
        pass


def open_heartbeat(
    path: str | Path | None, interval_s: float = 1.0, **kwargs: Any
) -> Heartbeat | NullHeartbeat:
    """The process's heartbeat: a :class:`Heartbeat` writing to ``path`` (``kwargs``: its
    ``role``, ``ident``, ``steps``, ``step_bound_s``), or without a path a :class:`NullHeartbeat`.
    """
    if path is None:
        return NullHeartbeat()
    return Heartbeat(path, interval_s=interval_s, **kwargs)


@dataclass(frozen=True)
class Health:
    healthy: bool
    message: str


def check(path: str | Path, now: float | None = None) -> Health:
    """Whether the heartbeat file at ``path`` is fresh (see the module docstring)."""
    now = time.time() if now is None else now
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        phase, fresh_until, written = data["phase"], float(data["fresh_until"]), float(data["time"])
        who = data["role"] + ("" if data.get("id") is None else f" {data['id']}")
    except FileNotFoundError:
        return Health(False, f"{path}: no heartbeat yet (the process has not started its loop)")
    except (OSError, ValueError, KeyError, TypeError) as err:
        return Health(False, f"{path}: unreadable heartbeat: {err}")
    step = data.get("step")
    where = (
        ""
        if step is None
        else f" at step {step}" + (f"/{data['steps']}" if data.get("steps") is not None else "")
    )
    age = now - written
    if now > fresh_until:
        return Health(
            False,
            f"{who} is stuck: {phase}{where}, last heartbeat {age:.1f} s ago "
            f"(it promised one within {fresh_until - written:.1f} s)",
        )
    if phase == "waiting" and data.get("waiting_for"):
        phase = f"waiting for {data['waiting_for']}"
    return Health(True, f"{who} {phase}{where}, last heartbeat {age:.1f} s ago")


def main(argv: list[str] | None = None) -> int:
    """``python -m dat_runtime.runtime.health [PATH]``: ``dat-runtime health`` without loading the
    command line (a tenth of its start-up time): the image's HEALTHCHECK, run every few seconds."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    where = args[0] if args else os.environ.get("DAT_HEARTBEAT")
    if not where:
        print("error: health: no heartbeat file: give PATH or set DAT_HEARTBEAT", file=sys.stderr)
        return 2
    state = check(where)
    print(
        ("healthy: " if state.healthy else "unhealthy: ") + state.message,
        file=sys.stdout if state.healthy else sys.stderr,
    )
    return 0 if state.healthy else 1


if __name__ == "__main__":
    raise SystemExit(main())
