"""The launcher's child processes: started, watched for ``READY``, stopped.

Every child is a fresh interpreter running ``python -m dat_runtime …`` (:mod:`subprocess`; never
``fork`` after Zenoh is loaded: docs/runtime.md, "Platform facts").  A thread per child reads its
stdout, the launcher protocol's lines (:mod:`dat_runtime.runtime.protocol`).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from dat_runtime.errors import TransportError
from dat_runtime.runtime import protocol

__all__ = ["Child", "spawn", "stop_all", "wait_ready"]


@dataclass
class Child:
    """One child process and what it printed on stdout."""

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


def spawn(name: str, args: list[str], env: dict[str, str]) -> Child:
    """Start ``python -m dat_runtime <args>`` with ``env``, its stdin and stdout piped."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dat_runtime", *args],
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
    threading.Thread(target=child.pump, name=f"pump-{name}", daemon=True).start()
    return child


def stop_all(children: list[Child], grace_s: float = 5.0) -> None:
    """Stop the agents first (they flush their last telemetry), then the monitor (it writes):
    SIGTERM, then SIGKILL after the grace."""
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


def wait_ready(children: list[Child], timeout_s: float) -> None:
    """Wait until every child printed ``READY``; TransportError if one exits or is late."""
    end = time.monotonic() + timeout_s
    for c in children:
        while not c.ready.wait(0.05):
            if c.proc.poll() is not None:
                raise TransportError(
                    f"{c.name} exited with status {c.proc.returncode} while starting"
                )
            if time.monotonic() > end:
                raise TransportError(f"{c.name} was not ready after {timeout_s:g} s")
