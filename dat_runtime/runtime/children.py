"""The launcher's child processes: started, watched for ``READY``, stopped.

Every child is a fresh interpreter running ``python -m dat_runtime …`` (:mod:`subprocess`; never
``fork`` after Zenoh is loaded: docs/runtime.md, "Platform facts").  A thread per child reads its
stdout, the launcher protocol's lines (:mod:`dat_runtime.runtime.protocol`).

Rules the stop path keeps (:func:`stop_all`), so that it returns within :func:`stop_bound`
whatever state the children are in:

- every wait has a deadline; after SIGKILL a child is waited for :data:`KILL_WAIT_S` at most;
- SIGTERM is followed by SIGCONT: a stopped (SIGSTOPped) child acts on SIGTERM only once it runs;
- nothing waits on a child's stdout: a process the child started may hold the pipe open after
  the child itself is gone, so the reader thread is a daemon and is never joined without a
  timeout (:meth:`Child.drain`), and the pipe is not closed under it;
- no exception may land inside :class:`subprocess.Popen`'s methods: a signal handler that raises
  in ``poll()`` or ``wait()`` leaves the Popen's internal waitpid lock held, after which that
  Popen can never be reaped (``poll()`` answers None, ``wait()`` blocks for ever).  The launcher
  therefore only notes signals while children run and acts on them between calls
  (:class:`~dat_runtime.runtime.signals.NotedSignals`); the loops here take a ``check`` that
  raises at such a point.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from dat_runtime.errors import TransportError
from dat_runtime.runtime import protocol

__all__ = [
    "KILL_WAIT_S",
    "MONITOR_EXTRA_GRACE_S",
    "Child",
    "spawn",
    "start_child",
    "stop_all",
    "stop_bound",
    "wait_ready",
]

KILL_WAIT_S = 2.0
"""How long a SIGKILLed child is waited for (the kernel ends it in milliseconds; one in an
uninterruptible sleep may take longer, and is then reported and left to the kernel)."""

MONITOR_EXTRA_GRACE_S = 10.0
"""The monitor's grace beyond the agents': it writes the results once they are gone."""


def _no_check() -> None:
    pass


@dataclass
class Child:
    """One child process and what it printed on stdout."""

    name: str
    proc: subprocess.Popen[str]
    ready: threading.Event = field(default_factory=threading.Event)
    lines: list[str] = field(default_factory=list)
    reader: threading.Thread | None = None

    def pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.strip()
            self.lines.append(line)
            if protocol.is_ready(line):
                self.ready.set()

    def drain(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the end of the child's stdout (every line read); whether
        it ended (not when a process the child started still holds the pipe)."""
        if self.reader is None:
            return True
        self.reader.join(timeout)
        return not self.reader.is_alive()

    def result(self) -> dict | None:
        """The agent's closing ``RESULT`` report, if it printed one."""
        return protocol.last_result(self.lines)


def start_child(name: str, argv: list[str], env: dict[str, str] | None) -> Child:
    """Start ``argv`` with ``env``, its stdin and stdout piped, and a daemon thread reading its
    stdout."""
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=False,
        # stay in the launcher's session: autogroup scheduling (Linux's default) shares the cores
        # between sessions, and a session of its own per process slows the lockstep hand-offs;
        # a terminal's Ctrl-C then reaches every child too, and each stops cleanly on its own
    )
    child = Child(name, proc)
    child.reader = threading.Thread(target=child.pump, name=f"pump-{name}", daemon=True)
    child.reader.start()
    return child


def spawn(name: str, args: list[str], env: dict[str, str]) -> Child:
    """Start ``python -m dat_runtime <args>`` with ``env`` (:func:`start_child`)."""
    return start_child(name, [sys.executable, "-m", "dat_runtime", *args], env)


def _role(child: Child) -> str:
    return child.name if child.name in ("monitor", "router") else "agent"


def stop_bound(grace_s: float) -> float:
    """The longest :func:`stop_all` with ``grace_s`` takes: three groups (agents, monitors,
    routers), each its grace and then :data:`KILL_WAIT_S` for the SIGKILLed ones."""
    return 3 * (grace_s + KILL_WAIT_S) + MONITOR_EXTRA_GRACE_S


def _send(child: Child, sig: signal.Signals) -> None:
    if child.proc.returncode is None:
        try:
            child.proc.send_signal(sig)
        except OSError:  # ended and reaped meanwhile
            pass


def _wait_group(group: list[Child], end: float) -> list[Child]:
    """Wait for each child of ``group`` until the monotonic time ``end``; those still running."""
    left = []
    for c in group:
        try:
            c.proc.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            left.append(c)
    return left


def stop_all(children: list[Child], grace_s: float = 5.0) -> list[Child]:
    """Stop the agents first (they flush their last telemetry), then the monitor (it writes),
    then a router: SIGTERM and SIGCONT, then SIGKILL after the grace (the monitor's is
    :data:`MONITOR_EXTRA_GRACE_S` longer).  Returns within :func:`stop_bound` (``grace_s``);
    returns the children that could not be reaped even after SIGKILL (normally none), each also
    named on stderr."""
    unreaped: list[Child] = []
    groups = {"agent": grace_s, "monitor": grace_s + MONITOR_EXTRA_GRACE_S, "router": grace_s}
    for role, grace in groups.items():
        group = [c for c in children if _role(c) == role]
        for c in group:
            if c.proc.poll() is None:
                _send(c, signal.SIGTERM)
                _send(c, signal.SIGCONT)
        left = _wait_group(group, time.monotonic() + grace)
        for c in left:
            _send(c, signal.SIGKILL)
        for c in _wait_group(left, time.monotonic() + KILL_WAIT_S):
            sys.stderr.write(
                f"launcher: {c.name} (pid {c.proc.pid}) was not reaped {KILL_WAIT_S:g} s after "
                "SIGKILL\n"
            )
            unreaped.append(c)
    return unreaped


def wait_ready(
    children: list[Child], timeout_s: float, check: Callable[[], None] = _no_check
) -> None:
    """Wait until every child printed ``READY``; TransportError if one exits or is late.
    ``check()`` is called between waits (it raises to stop waiting)."""
    end = time.monotonic() + timeout_s
    for c in children:
        while not c.ready.wait(0.05):
            check()
            if c.proc.poll() is not None:
                raise TransportError(
                    f"{c.name} exited with status {c.proc.returncode} while starting"
                )
            if time.monotonic() > end:
                raise TransportError(f"{c.name} was not ready after {timeout_s:g} s")
