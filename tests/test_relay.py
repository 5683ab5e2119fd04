"""The relay a cut-agent fault stalls (dat_runtime/runtime/relay.py), with real sockets over
loopback: bytes pass both ways in order; while it is cut nothing passes in either direction and
no connection is joined, and the connections stay open; after the heal what waited arrives, in
order; a close at one end reaches the other; a target that is down closes the client's
connection."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from dat_runtime.runtime.relay import Relay

QUIET_S = 0.4  # how long "nothing arrives" is watched for


@pytest.fixture
def router() -> Iterator[socket.socket]:
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(5.0)
    yield server
    server.close()


@pytest.fixture
def relay(router: socket.socket) -> Iterator[Relay]:
    r = Relay(router.getsockname())
    yield r
    r.close()


def _pair(relay: Relay, router: socket.socket) -> tuple[socket.socket, socket.socket]:
    client = socket.create_connection(("127.0.0.1", relay.port), timeout=5.0)
    upstream, _ = router.accept()
    upstream.settimeout(5.0)
    return client, upstream


def _read(sock: socket.socket, size: int) -> bytes:
    got = b""
    while len(got) < size:
        chunk = sock.recv(size - len(got))
        if not chunk:
            break
        got += chunk
    return got


def _silent(sock: socket.socket) -> bool:
    sock.settimeout(QUIET_S)
    try:
        return not sock.recv(1)
    except TimeoutError:
        return True
    finally:
        sock.settimeout(5.0)


def test_bytes_pass_both_ways_in_order(relay: Relay, router: socket.socket) -> None:
    client, upstream = _pair(relay, router)
    data = bytes(range(256)) * 4096  # 1 MiB: more than the relay buffers per direction
    client.sendall(data)
    assert _read(upstream, len(data)) == data
    upstream.sendall(data[::-1])
    assert _read(client, len(data)) == data[::-1]
    assert relay.endpoint == f"tcp/127.0.0.1:{relay.port}"


def test_a_cut_stalls_both_ways_and_the_heal_delivers_what_waited(
    relay: Relay, router: socket.socket
) -> None:
    client, upstream = _pair(relay, router)
    client.sendall(b"before")
    assert _read(upstream, 6) == b"before"
    relay.cut()
    assert relay.is_cut and relay.cuts == 1
    client.sendall(b"up during the cut")
    upstream.sendall(b"down during the cut")
    assert _silent(upstream) and _silent(client)
    # a new connection is accepted by the kernel, but not joined to the target while cut
    late = socket.create_connection(("127.0.0.1", relay.port), timeout=5.0)
    router.settimeout(QUIET_S)
    with pytest.raises(TimeoutError):
        router.accept()
    router.settimeout(5.0)
    relay.heal()
    assert _read(upstream, 17) == b"up during the cut"
    assert _read(client, 19) == b"down during the cut"
    joined, _ = router.accept()  # the connection that waited is joined now
    late.sendall(b"late")
    assert _read(joined, 4) == b"late"
    for s in (client, upstream, late, joined):
        s.close()


def test_a_close_at_one_end_closes_the_other(relay: Relay, router: socket.socket) -> None:
    client, upstream = _pair(relay, router)
    upstream.sendall(b"last words")
    upstream.close()
    assert _read(client, 10) == b"last words"
    assert client.recv(1) == b""  # then the end of the stream
    client2, upstream2 = _pair(relay, router)
    client2.close()
    assert upstream2.recv(1) == b""


def test_a_target_that_is_down_closes_the_clients_connection(router: socket.socket) -> None:
    gone = router.getsockname()
    router.close()  # nothing listens there now
    relay = Relay(gone)
    try:
        client = socket.create_connection(("127.0.0.1", relay.port), timeout=5.0)
        try:
            assert client.recv(1) == b""
        except ConnectionResetError:
            pass
    finally:
        relay.close()


def test_close_ends_every_connection_and_the_port(relay: Relay, router: socket.socket) -> None:
    client, upstream = _pair(relay, router)
    relay.close()
    assert upstream.recv(1) == b""
    assert client.recv(1) == b""
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", relay.port), timeout=5.0)
    relay.close()  # idempotent
