"""A TCP relay between one agent and the run's router, which a fault plan can cut
(docs/faults.md, "cut-agent").

``run --router`` with a ``cut-agent`` fault makes agent i connect to a :class:`Relay` of the
launcher's instead of to the router: every connection accepted on the relay's loopback port is
joined to a new connection to the router, and bytes are forwarded both ways as they come.  Agent
i, a client of the router, has no other link, so the relay carries all its traffic.

:meth:`Relay.cut` stalls the relay until :meth:`Relay.heal`: nothing is read from or written to
any of its connections, and no connection is taken from the listening socket.  This is what a
network partition does to TCP connections that outlive it: what the two ends send waits, in their
own buffers, and no keep-alive passes, so each end's Zenoh lease runs out if the cut lasts longer
and it closes the session; a new connection is accepted by the kernel but nothing passes on it,
so the client's open times out, as an unanswered SYN would.  After the heal what waited is
forwarded, in order, and a connection one end closed is closed at the other.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
from dataclasses import dataclass, field

__all__ = ["BUFFER", "Relay"]

BUFFER = 256 * 1024
"""Bytes read from one end and not yet written to the other, at most, per direction: past it the
relay reads no more from that end (TCP's own back-pressure then holds its sender)."""

_TICK_S = 0.05


@dataclass(eq=False)
class _End:
    sock: socket.socket
    peer: _End | None = None
    out: bytearray = field(default_factory=bytearray)  # read from the peer, to write here
    eof: bool = False  # the peer closed: close this end once ``out`` is written


class Relay:
    """Forwards every connection made to ``127.0.0.1:port`` (:attr:`port`, free when made) to
    ``target`` (host, port), on a thread of its own, until :meth:`close`."""

    def __init__(self, target: tuple[str, int], *, name: str = "relay") -> None:
        self.target = target
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.setblocking(False)
        self.port: int = self._listener.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._ends: set[_End] = set()
        self._lock = threading.Lock()
        self._cut = False
        self._closing = threading.Event()
        self.cuts = 0  # cuts begun
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        """The relay's Zenoh endpoint: an agent connects here instead of to the router."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def is_cut(self) -> bool:
        return self._cut

    def cut(self) -> None:
        """Stall every connection and take no new one; nothing passes once this returns."""
        with self._lock:
            self._cut = True
            self.cuts += 1

    def heal(self) -> None:
        """Forward again what waited, and take the connections that waited."""
        with self._lock:
            self._cut = False

    def close(self) -> None:
        """Close every connection and the listening socket; idempotent."""
        self._closing.set()
        self._thread.join(5.0)
        with self._lock:
            for end in list(self._ends):
                self._drop(end)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(self._listener)
            self._listener.close()
            self._sel.close()

    # -- the thread --------------------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._closing.is_set():
            if self._cut:
                self._closing.wait(_TICK_S)
                continue
            ready = self._sel.select(_TICK_S)
            with self._lock:
                if self._cut or self._closing.is_set():
                    continue
                for key, mask in ready:
                    if key.data is None:
                        self._accept()
                    elif key.data in self._ends:
                        self._serve(key.data, mask)
                for end in list(self._ends):
                    self._watch(end)

    def _accept(self) -> None:
        try:
            near, _ = self._listener.accept()
        except BlockingIOError:
            return
        try:
            far = socket.create_connection(self.target, timeout=1.0)
        except OSError:  # the router is down: the client sees its connection closed
            near.close()
            return
        a, b = _End(near), _End(far)
        a.peer, b.peer = b, a
        for end in (a, b):
            end.sock.setblocking(False)
            end.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._ends.add(end)
            self._sel.register(end.sock, selectors.EVENT_READ, end)

    def _serve(self, end: _End, mask: int) -> None:
        peer = end.peer
        assert peer is not None
        if mask & selectors.EVENT_WRITE and end.out:
            try:
                sent = end.sock.send(end.out)
            except BlockingIOError:
                sent = 0
            except OSError:
                self._drop(end)
                return
            del end.out[:sent]
        if mask & selectors.EVENT_READ and end in self._ends:
            try:
                data = end.sock.recv(65536)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if data:
                peer.out += data
            else:  # this end closed: its peer is closed once what it read is written
                peer.eof = True
                self._close_end(end)

    def _watch(self, end: _End) -> None:
        """Register ``end`` for what it can do now, or close it when it is done."""
        if end not in self._ends:
            return
        if end.eof and not end.out:
            self._close_end(end)
            return
        peer = end.peer
        mask = 0
        if peer is not None and peer in self._ends and len(peer.out) < BUFFER:
            mask |= selectors.EVENT_READ
        if end.out:
            mask |= selectors.EVENT_WRITE
        if mask == 0:  # its peer is gone and nothing is left to write
            self._close_end(end)
            return
        self._sel.modify(end.sock, mask, end)

    def _close_end(self, end: _End) -> None:
        if end not in self._ends:
            return
        self._ends.discard(end)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(end.sock)
        end.sock.close()
        peer = end.peer
        if peer is not None and peer in self._ends:
            peer.eof = True

    def _drop(self, end: _End) -> None:
        """A broken connection: both its ends are closed at once."""
        peer = end.peer
        self._close_end(end)
        if peer is not None:
            peer.out.clear()
            self._close_end(peer)
