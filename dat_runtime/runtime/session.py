"""Where a process's Zenoh session listens and connects, and opening it.

:class:`Network` is what the command line, ``DAT_*`` and ``ZENOH_CONFIG`` say about a process's
session (mode, endpoints, config file); :func:`open_session` opens it.  A client session
(``mode: client``) keeps trying its connect endpoints until ``runtime.ready_timeout_s`` has passed,
so processes may be started in any order: agents and the monitor before their router.  Each
attempt lasts :data:`ATTEMPT_MS`, and a signal is acted on between two attempts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from dat_runtime.errors import TransportError
from dat_runtime.runtime.protocol import say
from dat_runtime.transport.zenoh_errors import zenoh_errors
from dat_runtime.transport.zenoh_transport import Mode, make_config

__all__ = ["ATTEMPT_MS", "Network", "endpoints", "open_session", "session_mode"]

ATTEMPT_MS = 1000
"""A client's connection attempt lasts this long; between attempts signals are handled."""


@dataclass(frozen=True)
class Network:
    """Where a process's Zenoh session listens and connects.

    ``mode`` None: the config file's mode, else peer; empty ``listen`` / ``connect``: the config
    file's endpoints, else none.
    """

    mode: Mode | None = "peer"
    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    config_file: str | None = None

    def zenoh_config(
        self, lease_ms: int | None = None, connect_timeout_ms: int = 10_000
    ) -> zenoh.Config:
        return make_config(
            mode=self.mode,
            listen=self.listen,
            connect=self.connect,
            config_file=self.config_file,
            lease_ms=lease_ms,
            connect_timeout_ms=connect_timeout_ms,
        )


def open_session(net: Network, lease_ms: int | None, wait_s: float, who: str = "") -> zenoh.Session:
    """Open ``net``'s session.  A client retries its connect endpoints for up to ``wait_s``
    seconds, in attempts of :data:`ATTEMPT_MS` (a signal is acted on between two attempts).
    ``who`` names the process in the error."""
    config = net.zenoh_config(lease_ms, ATTEMPT_MS)
    client = json.loads(config.get_json("mode")) == "client"
    deadline = time.monotonic() + wait_s
    prefix = f"{who}: " if who else ""
    waited = False
    while True:
        where = ", ".join(endpoints(config, "connect/endpoints")) or "none"
        try:
            context = f"{prefix}opening the Zenoh session failed (connect endpoints: {where})"
            with zenoh_errors(TransportError, context):
                session = zenoh.open(config)
        except TransportError:
            if not client or time.monotonic() >= deadline:
                raise
            if not waited:
                say(f"waiting for a Zenoh router at {where} (up to {wait_s:.0f} s)")
                waited = True
            config = net.zenoh_config(lease_ms, ATTEMPT_MS)  # used up by open
            continue
        if waited:
            say("connected to the Zenoh router")
        return session


def session_mode(net: Network) -> str:
    """The Zenoh mode ``net`` opens in (its own, or its config file's)."""
    return json.loads(net.zenoh_config().get_json("mode"))


def endpoints(config: zenoh.Config, key: str) -> list[str]:
    """``listen/endpoints`` or ``connect/endpoints``: a list, or one list per mode in a file."""
    value = json.loads(config.get_json(key)) or []
    if isinstance(value, dict):
        value = value.get(json.loads(config.get_json("mode")) or "peer", [])
    return [str(v) for v in value]
