"""The monitor's journal: every telemetry payload it took in, appended to the results directory.

A monitor killed at any instant (SIGKILL included) loses nothing it had assembled: restarted with
``--resume`` it replays its journal, then recovers what it missed while it was down from the
agents' telemetry caches (:mod:`dat_runtime.transport.zenoh_transport`).  The monitor tells an
agent it holds its steps (the ack) only once they are in the journal.

File ``telemetry.journal`` in the results directory, little-endian::

    header   4 bytes  b"DATJ", u8 version (1), 3 zero bytes,
             32 bytes SHA-256 of the run's config (canonical JSON), so a resume never mixes runs
    records  u32 length L of the payload, u32 CRC-32 of the next 8 + L bytes,
             u32 agent id (the key the payload came on), u32 flags, then the payload: a TELEMETRY
             payload exactly as received (docs/wire-format.md)

Flags: bit 0 — the payload was published before the monitor instance that journaled it started
(it came from an agent's cache).  A record with agent id ``START`` and no payload marks a start of
the monitor.  Records are appended whole with ``write(2)`` on an ``O_APPEND`` descriptor; data
handed to the kernel survives the process being killed.  A crash during a write can leave a torn
last record: it fails its length or CRC check, and the file is cut back to the last whole record
when it is opened again.  :meth:`Journal.sync` (``fsync``) makes it survive the machine too.
The framing is :mod:`.journal_file`'s, shared with the agents' own journals.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from dat_runtime.runtime.journal_file import START, Journal, Record, read

__all__ = ["NAME", "START", "RECOVERED", "Record", "Journal", "config_digest", "read"]

NAME = "telemetry.journal"
RECOVERED = 1  # flag: published before the journaling monitor started


def config_digest(config: dict[str, Any]) -> bytes:
    """SHA-256 of a config (``model_dump(mode="json")``) as canonical JSON."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).digest()
