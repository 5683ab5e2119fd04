"""How a dat-runtime process stops: SIGTERM, SIGINT and SIGHUP become :class:`Stopped`.

A process stops cleanly on any of them: its Zenoh session is closed (an open session can hang the
exit: docs/runtime.md, "Platform facts") and the monitor still writes what it has.  This holds for
a process that is PID 1 (a container's entry point): the handlers are Python's own, and no wait
blocks in native code for long, so the kernel delivers the signal and Python acts on it.

- :func:`on_signals`: the first signal raises :class:`Stopped` in the main thread, the later ones
  are ignored (a clean stop once begun is not cut short); optionally the process asks to be sent
  SIGTERM when its parent (a launcher) dies.
- :class:`NotedSignals`: inside ``with``, the first signal is only noted, for a loop that looks at
  it where it has nothing half done (the monitor's).
- :func:`ignore_signals`: from now on every such signal is ignored (while results are written).

SIGKILL still ends a process.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any

__all__ = ["STOP_SIGNALS", "NotedSignals", "Stopped", "ignore_signals", "on_signals"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
"""The signals that stop a process."""


class Stopped(Exception):
    """SIGTERM, SIGINT or SIGHUP arrived (or the parent is already gone)."""


def _ignored(signum: int, frame: Any) -> None:
    pass


def ignore_signals() -> None:
    """From now on SIGTERM, SIGINT and SIGHUP are ignored (used while writing results).

    By a handler that does nothing, not SIG_IGN: a signal that arrived just before, whose Python
    handler has not run yet, would otherwise raise "OSError: Signal 15 ignored due to race
    condition" wherever the main thread is.
    """
    for sig in STOP_SIGNALS:
        signal.signal(sig, _ignored)


class NotedSignals:
    """Inside ``with``, the first SIGTERM, SIGINT or SIGHUP is noted in ``name``, not raised (the
    later ones are ignored, as after :func:`on_signals`' first); the code inside looks at ``name``
    where it has nothing half done.  Leaving without a signal puts the handlers back.

    For a loop that takes data off a queue: a :class:`Stopped` raised wherever the main thread
    happens to be loses what it has just taken and not yet kept.  A signal usually reaches one of
    Zenoh's threads, and the main thread runs the Python handler only when it next wakes, which
    may be with data just taken from ``get`` (at a Ctrl-C, typically an agent's last batch).
    """

    def __init__(self) -> None:
        self.name: str | None = None

    def _note(self, signum: int, frame: Any) -> None:
        ignore_signals()
        self.name = signal.Signals(signum).name

    def __enter__(self) -> NotedSignals:
        self._old = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.name is None:
            for sig, handler in self._old.items():
                signal.signal(sig, handler)


def on_signals(*, die_with_parent: bool = False) -> None:
    """Turn SIGTERM, SIGINT and SIGHUP into :class:`Stopped` in the main thread.

    Only the first: the ones after it are ignored, so a second signal cannot cut short the clean
    stop the first began (a terminal's Ctrl-C reaches a whole process group, and the launcher's
    SIGTERM follows it; an agent's last telemetry flush must survive both).

    ``die_with_parent``: ask Linux to send SIGTERM when the parent (a launcher) dies, even by
    SIGKILL, so a launched process is never left behind.
    """

    def handler(signum: int, frame: Any) -> None:
        ignore_signals()
        raise Stopped(signal.Signals(signum).name)

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    if die_with_parent and sys.platform == "linux":
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
        if os.getppid() == 1:  # the parent is already gone
            raise Stopped("parent exited")
