"""Loopback endpoints on free ports, for processes that all run on one host.

The tests and the benches start agents, monitors and routers on 127.0.0.1, as does ``dat-runtime
run``'s launcher (:mod:`dat_runtime.runtime.launcher`), which gives the monitor and every agent a
port of its own.  Nothing here imports Zenoh.
"""

from __future__ import annotations

import socket

__all__ = ["free_tcp_ports", "loopback"]


def loopback(port: int) -> str:
    """The loopback TCP endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{int(port)}"


def free_tcp_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports on 127.0.0.1 that were free a moment ago."""
    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()
