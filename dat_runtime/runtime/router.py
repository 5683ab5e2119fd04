"""``dat-runtime router``: a Zenoh router in this process, for runs across machines (the agents and
the monitor are its clients), until SIGTERM or SIGINT.

The router's session has the run's lease (``runtime.lease_ms``, as every agent and the monitor):
the lease a session announces is how long its peers wait in silence before they take it for gone,
so a client cut off from its router (a link down, the router's host gone) learns it, and starts
reconnecting, after this lease, not after Zenoh's default of 10 s.

Its Zenoh runtime has more threads than Zenoh's default (:data:`RUNTIME_THREADS`, set through
``ZENOH_RUNTIME`` unless the environment sets it).  A router forwards a message on the thread
that received it, and a message with ``CongestionControl.BLOCK`` bound for a session whose queue
is full (its link dead, a site cut off: its socket's send buffer and a 64 KB batch are taken)
waits there for room.  With Zenoh's default of two receiving threads, two such waits stop the
router's reception on every link, the links that do not cross the cut included.

How long such a wait lasts is bounded by the router's ``block.wait_before_close``
(:func:`block_wait_us`), not by the dead session's lease: the waiting message holds the lock of
that session's queue, and closing the session (at its lease, or for any other reason) first takes
that lock, so it happens only once the wait is over.  When the wait ends with the queue still
full, Zenoh closes that session (reason ``UNRESPONSIVE``: "Unable to push non droppable network
message to <zid>. Closing transport!", an error in Zenoh's log), drops what it held, and the
messages of every other session flow again.  Zenoh's default wait is 5 s, longer than the run's
lease; the router's is a quarter of the lease, Zenoh's keep-alive interval.  A session whose link
is alive takes a batch (64 KB) from its queue far sooner than that, so only a session that has
stopped taking anything is closed; its client reconnects as after any lost link.  The agents' and
the monitor's own sessions keep Zenoh's default: a process's own put waits for its router as long
as before.

Zenoh's own log is on when ``RUST_LOG`` is set (``RUST_LOG=error`` shows such closes;
deploy/compose.yaml sets it), and goes to the router's stdout, after its ``READY``."""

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

__all__ = ["DEFAULT_LISTEN", "block_wait_us", "router_main"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where a router listens when neither the command line nor its config file says."""

RUNTIME_THREADS = "(tx: (worker_threads: 4), rx: (worker_threads: 4), net: (worker_threads: 2))"
"""The router's ``ZENOH_RUNTIME``: worker threads of Zenoh's transmit, receive and network
runtimes (Zenoh's defaults: 1, 2 and 1); read by Zenoh when the first session opens."""

DEFAULT_LEASE_MS: int = RuntimeConfig.model_fields["lease_ms"].default
"""The router's lease when none is given: ``runtime.lease_ms``'s default, the agents' lease."""


BLOCK_WAIT_KEY = "transport/link/tx/queue/congestion_control/block/wait_before_close"
"""Zenoh's config key (microseconds): how long a ``CongestionControl.BLOCK`` message waits for room
in a session's queue before Zenoh closes that session."""


def block_wait_us(lease_ms: int) -> int:
    """The router's ``block.wait_before_close`` in microseconds for a session lease of
    ``lease_ms``: a quarter of the lease (the keep-alive interval, Zenoh's ``keep_alive`` of 4)."""
    return lease_ms * 1000 // 4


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
    heartbeat file there every ``heartbeat_s`` seconds.  ``lease_ms``: the session's lease, and
    through :func:`block_wait_us` how long a session's full queue may hold a message (module
    docstring).
    """
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME_THREADS)
    zenoh.try_init_log_from_env()
    hb = open_heartbeat(heartbeat, heartbeat_s, role="router")
    hb.waiting(10.0, "the Zenoh session")
    common = {
        "mode": "router",
        "connect": net.connect,
        "config_file": net.config_file,
        "options": {BLOCK_WAIT_KEY: block_wait_us(lease_ms)},
    }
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
