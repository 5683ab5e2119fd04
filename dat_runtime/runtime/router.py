"""``dat-runtime router``: a Zenoh router in this process, for runs across machines (the agents and
the monitor are its clients), until SIGTERM or SIGINT.

The router's session has the run's lease (``runtime.lease_ms``, as every agent and the monitor):
the lease a session announces is how long its peers wait in silence before they take it for gone,
so a client cut off from its router (a link down, the router's host gone) learns it, and starts
reconnecting, after this lease, not after Zenoh's default of 10 s.

Its Zenoh runtime has more threads than Zenoh's default (:data:`RUNTIME_THREADS`, set through
``ZENOH_RUNTIME`` unless the environment sets it).  A router forwards a message on the thread
that received it, and a message with ``CongestionControl.BLOCK`` bound for a session whose link is
dead (a site cut off) waits there for room in that session's queue, until the session's lease
expires.  With Zenoh's default of two receiving threads, two such waits stop the router's
reception on every link, the links that do not cross the cut included, and delay the expiry of
the dead sessions themselves (it runs on those threads too)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import zenoh

from dat_runtime.config import RuntimeConfig
from dat_runtime.errors import TransportError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.health import open_heartbeat
from dat_runtime.runtime.protocol import say
from dat_runtime.runtime.session import Network, endpoints
from dat_runtime.runtime.signals import Stopped
from dat_runtime.transport.zenoh_errors import zenoh_errors
from dat_runtime.transport.zenoh_transport import make_config

__all__ = ["DEFAULT_LISTEN", "router_main"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where a router listens when neither the command line nor its config file says."""

RUNTIME_THREADS = "(tx: (worker_threads: 4), rx: (worker_threads: 4), net: (worker_threads: 2))"
"""The router's ``ZENOH_RUNTIME``: worker threads of Zenoh's transmit, receive and network
runtimes (Zenoh's defaults: 1, 2 and 1); read by Zenoh when the first session opens."""

DEFAULT_LEASE_MS: int = RuntimeConfig.model_fields["lease_ms"].default
"""The router's lease when none is given: ``runtime.lease_ms``'s default, the agents' lease."""


def router_main(
    net: Network,
    *,
    announce: bool = False,
    heartbeat: Path | None = None,
    heartbeat_s: float = 1.0,
    lease_ms: int = DEFAULT_LEASE_MS,
) -> None:
    """Route until SIGTERM or SIGINT (``on_signals`` must be installed).

    Empty ``net.listen``: the config file's listen endpoints, or :data:`DEFAULT_LISTEN`.
    ``announce``: print ``READY`` once listening (:mod:`.protocol`).  ``heartbeat``: write the
    heartbeat file there every ``heartbeat_s`` seconds.  ``lease_ms``: the session's lease (module
    docstring).
    """
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME_THREADS)
    hb = open_heartbeat(heartbeat, heartbeat_s, role="router")
    hb.waiting(10.0, "the Zenoh session")
    common = {"mode": "router", "connect": net.connect, "config_file": net.config_file}
    config = make_config(listen=net.listen, lease_ms=lease_ms, **common)
    if not endpoints(config, "listen/endpoints"):
        config = make_config(listen=[DEFAULT_LISTEN], lease_ms=lease_ms, **common)
    listening = ", ".join(endpoints(config, "listen/endpoints"))
    with zenoh_errors(TransportError, f"the router cannot listen on {listening}"):
        session = zenoh.open(config)
    try:
        if announce:
            protocol.announce_ready()
        say(f"router listening on {listening}")
        while True:
            hb.step()
            time.sleep(hb.interval_s)
    except Stopped:
        pass
    finally:
        session.close()
