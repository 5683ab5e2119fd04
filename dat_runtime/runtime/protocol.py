"""The launcher protocol, both sides: what a child process prints and reads, and how the launcher
(:mod:`dat_runtime.runtime.launcher`) reads and writes it.

A child started with ``--announce`` writes protocol lines, and only those, on stdout:

- ``READY``: the process is ready (the monitor subscribes to the telemetry; an agent sees its
  neighbours and the monitor);
- ``RESULT <json>``: an agent's last line, what it did (:func:`announce_result`).

An agent started with ``--wait-go`` then reads one line on stdin, ``GO <epoch>``: the common start
time (``time.time()`` seconds), written by the launcher to every agent once all are ready.

Everything meant for people goes to stderr (:func:`say`).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable
from typing import IO, Any

from dat_runtime.errors import TransportError

__all__ = [
    "announce_ready",
    "announce_result",
    "is_ready",
    "last_result",
    "say",
    "send_go",
    "wait_go",
]

_READY = "READY"
_GO = "GO"
_RESULT = "RESULT "


def say(text: str) -> None:
    """One line for people, on stderr."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _announce(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


# -- the child's side ----------------------------------------------------------------------------


def announce_ready() -> None:
    """Tell the launcher this process is ready."""
    _announce(_READY)


def announce_result(report: dict[str, Any]) -> None:
    """An agent's last line: ``report`` as JSON."""
    _announce(_RESULT + json.dumps(report))


def wait_go(stdin: IO[str] | None = None) -> float:
    """Block until the launcher writes ``GO <epoch>``; returns the epoch (``time.time()`` s)."""
    line = (stdin or sys.stdin).readline()
    parts = line.split()
    if len(parts) != 2 or parts[0] != _GO:
        raise TransportError(f"expected 'GO <epoch>' from the launcher, got {line!r}")
    try:
        return float(parts[1])
    except ValueError:
        raise TransportError(f"expected 'GO <epoch>' from the launcher, got {line!r}") from None


# -- the launcher's side -------------------------------------------------------------------------


def is_ready(line: str) -> bool:
    """Whether ``line`` (one line of a child's stdout, stripped) says the child is ready."""
    return line == _READY


def last_result(lines: Iterable[str]) -> dict[str, Any] | None:
    """The report of the last ``RESULT`` line among a child's stdout lines (stripped), if any."""
    for line in reversed(list(lines)):
        if line.startswith(_RESULT):
            try:
                report = json.loads(line[len(_RESULT) :])
            except ValueError:
                return None
            return report if isinstance(report, dict) else None
    return None


def send_go(stdin: IO[str], epoch: float) -> None:
    """Write ``GO <epoch>`` to an agent waiting for it (its stdin)."""
    stdin.write(f"{_GO} {epoch!r}\n")
    stdin.flush()
