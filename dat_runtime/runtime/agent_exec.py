"""The second stage of ``dat-runtime agent``: the agent itself, in a lean process.

``dat-runtime agent`` reads its options (flags, ``DAT_*``, ``ZENOH_CONFIG``) and validates the
configuration with pydantic, then replaces itself (``execve``: same PID, same open pipes, same
command line ``python -m dat_runtime agent …``, so ``ps`` and ``pgrep`` see no change) with a
fresh interpreter whose ``python -m dat_runtime`` finds :data:`PLAN_ENV` in its environment: it
reads the validated :class:`~dat_runtime.runtime.agent_process.AgentPlan` from there (an anonymous
in-memory file the first stage wrote, ``fd:N``; a temporary file, ``file:PATH``, where there is no
``memfd_create``) and runs the agent (:func:`~dat_runtime.runtime.agent_process.agent_main`).
This process never loads the command-line framework, the configuration models or pydantic, nor
the monitor, its journal, the results or the dashboard: together they cost an agent about a fifth
of its memory and do nothing after the start.  Nothing is forked (never fork after Zenoh is
loaded: docs/runtime.md, "Platform facts"; here Zenoh is not even loaded yet when the first stage
execs).

A realtime agent started after the run's common start time (``runtime.start_at``) joins the run
under way (:func:`joining_late`), as ``--rejoin`` asks: it is a process started again by a
container engine's restart policy, a pod's kubelet or a person, none of which can pass ``--rejoin``
to the restart only, and the steps before the clock's are over for it either way.

Exit codes are those of ``dat-runtime``: 0 done, 2 an error (one line on stderr), 143 SIGTERM or
SIGINT.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import sys
import tempfile
import time

from dat_runtime.errors import DatError
from dat_runtime.runtime.agent_process import AgentPlan, agent_main
from dat_runtime.runtime.protocol import say
from dat_runtime.runtime.signals import Stopped, on_signals

__all__ = ["PLAN_ENV", "exec_agent", "joining_late", "read_plan", "second_stage", "write_plan"]

PLAN_ENV = "_DAT_AGENT_PLAN"
"""Where the second stage finds its plan (removed from its environment as it is read)."""

# held back from the exec until the second stage has its handlers: the signal mask survives an
# execve, so a SIGTERM sent meanwhile ends the agent as one sent later does (exit code 143)
_SIGNALS = {signal.SIGTERM, signal.SIGINT, signal.SIGHUP}


def exec_agent(plan: AgentPlan) -> None:
    """Replace this process with the agent's second stage running ``plan``; does not return.

    Without an interpreter path to exec (an embedded Python), the agent runs in this process.
    """
    if not sys.executable:
        sys.exit(_run(plan))
    where = write_plan(plan)
    args = sys.argv[1:]  # the command line stays what it was (ps, pgrep, the tests' lookups)
    if args[:1] != ["agent"]:  # called from Python, not from the command line
        args = ["agent", "--id", str(plan.agent_id)]
    sys.stdout.flush()
    sys.stderr.flush()
    signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    os.execve(
        sys.executable,
        [sys.executable, "-m", "dat_runtime", *args],
        {**os.environ, PLAN_ENV: where},
    )


def write_plan(plan: AgentPlan) -> str:
    """Write ``plan`` where an exec'd process can read it; returns the :data:`PLAN_ENV` value."""
    data = pickle.dumps(plan, protocol=pickle.HIGHEST_PROTOCOL)
    if hasattr(os, "memfd_create"):  # Linux: nothing on disk, gone with the last descriptor
        fd = os.memfd_create("dat-agent-plan", 0)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.lseek(fd, 0, os.SEEK_SET)
        os.set_inheritable(fd, True)
        return f"fd:{fd}"
    fd, path = tempfile.mkstemp(prefix="dat-agent-", suffix=".plan")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return f"file:{path}"


def read_plan() -> AgentPlan:
    """The plan the first stage left in :data:`PLAN_ENV` (the variable is removed)."""
    where = os.environ.pop(PLAN_ENV, "")
    kind, _, value = where.partition(":")
    if kind == "fd":
        with os.fdopen(int(value), "rb") as f:
            plan = pickle.load(f)
    elif kind == "file":
        try:
            with open(value, "rb") as f:
                plan = pickle.load(f)
        finally:
            os.unlink(value)
    else:
        raise SystemExit(f"{PLAN_ENV}={where!r}: expected fd:N or file:PATH")
    if not isinstance(plan, AgentPlan):
        raise SystemExit(f"{PLAN_ENV}: not an agent plan but a {type(plan).__name__}")
    return plan


def joining_late(plan: AgentPlan, now: float | None = None) -> AgentPlan:
    """``plan`` with ``rejoin`` set if it is a realtime agent's and the run's common start time
    has passed (``now``: ``time.time()``); otherwise ``plan`` itself.  An agent that waits for
    the launcher's ``GO`` is given its start time there (and ``--rejoin`` when restarted).  Under
    the lockstep clock there is no common time to tell a restart by: an agent rejoins only when
    told (``--rejoin``).
    """
    spec = plan.spec
    if plan.rejoin or plan.wait_go or spec.clock != "realtime" or spec.start_at is None:
        return plan
    late = (time.time() if now is None else now) - spec.start_at
    if late < 0:
        return plan
    say(
        f"agent {plan.agent_id}: the run started {late:.1f} s ago (runtime.start_at): "
        "joining it under way"
    )
    return dataclasses.replace(plan, rejoin=True)


def _run(plan: AgentPlan) -> int:
    """Run the agent; returns the exit code."""
    from dat_runtime.runtime.agent import memory_mb

    try:
        on_signals(die_with_parent=plan.announce)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)
        res = agent_main(joining_late(plan))
    except Stopped:
        return 143
    except DatError as err:
        sys.stderr.write(f"error: {err}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        return 130
    c = res.counters
    rss, uss = memory_mb()
    sys.stderr.write(
        f"agent {plan.agent_id}: {res.steps_done} steps at {res.steps_per_s:.0f} steps/s "
        f"({res.cpu_us_per_step:.0f} µs CPU per step in the main thread), "
        f"RSS {rss:.1f} MB, USS {uss:.1f} MB (RSS after warm-up {res.rss_warm_mb:.1f} MB); "
        f"received {c.received}, injected drops {c.injected_drops}, "
        f"lost {c.lost}, late {c.late}, invalid {c.invalid}\n"
    )
    sys.stderr.flush()
    return 0


def second_stage() -> None:
    """``python -m dat_runtime`` with :data:`PLAN_ENV` set: run the agent, exit with its code."""
    sys.exit(_run(read_plan()))
