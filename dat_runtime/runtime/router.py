"""``dat-runtime router``: a Zenoh router in this process, for runs across machines (the agents and
the monitor are its clients), until SIGTERM or SIGINT."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh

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


def router_main(
    net: Network,
    *,
    announce: bool = False,
    heartbeat: Path | None = None,
    heartbeat_s: float = 1.0,
) -> None:
    """Route until SIGTERM or SIGINT (``on_signals`` must be installed).

    Empty ``net.listen``: the config file's listen endpoints, or :data:`DEFAULT_LISTEN`.
    ``announce``: print ``READY`` once listening (:mod:`.protocol`).  ``heartbeat``: write the
    heartbeat file there every ``heartbeat_s`` seconds.
    """
    hb = open_heartbeat(heartbeat, heartbeat_s, role="router")
    hb.waiting(10.0, "the Zenoh session")
    config = make_config(
        mode="router", listen=net.listen, connect=net.connect, config_file=net.config_file
    )
    if not endpoints(config, "listen/endpoints"):
        config = make_config(
            mode="router", listen=[DEFAULT_LISTEN], connect=net.connect, config_file=net.config_file
        )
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
