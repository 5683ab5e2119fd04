"""Transport layer: the Transport interface, the wire codec and keys, in-process and Zenoh
transports, and the fault shim (docs/design.md §3, §4).

Importing this package does not import ``zenoh`` (so the simulator and forking code stay safe);
``ZenohTransport`` and ``make_config`` are loaded on first access.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dat_runtime.transport.base import Inbox, LinkCounters, Transport, total
from dat_runtime.transport.inprocess import InProcessHub, InProcessTransport
from dat_runtime.transport.shim import FaultShim, GilbertElliott

if TYPE_CHECKING:
    from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

__all__ = [
    "Inbox",
    "LinkCounters",
    "Transport",
    "total",
    "InProcessHub",
    "InProcessTransport",
    "FaultShim",
    "GilbertElliott",
    "ZenohTransport",
    "make_config",
]

_LAZY = {"ZenohTransport", "make_config"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from dat_runtime.transport import zenoh_transport

        return getattr(zenoh_transport, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
