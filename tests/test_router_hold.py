"""A session the router can no longer reach does not hold the others' messages back for long.

The router forwards on the thread that received a message, and a ``CongestionControl.BLOCK``
message bound for a session whose queue is full waits there until Zenoh gives up on that session
(``block.wait_before_close``): meanwhile nothing else arriving on the same link is forwarded, and
the sender's own put waits for its router.  With Zenoh's default (5 s) the sender's own put waits
as long as that, and the sender's session is closed with what it had queued.  ``dat-runtime
router`` waits a quarter of its lease (:func:`dat_runtime.runtime.router.block_wait_us`), so the
publisher's session stays up and a subscriber that stayed reachable receives every message.

Network namespaces as in tests/test_multihost.py: the router on one host, a publisher and a live
subscriber on two others, and a third subscriber whose host's link goes down while the publisher
sends 8 KB messages with BLOCK.  Needs root and ``ip`` (iproute2).
"""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import stop
from tests.helpers import Lines, start
from tests.test_compose import UNRESPONSIVE
from tests.test_multihost import HOSTS, SUBNET, _ip, _root_and_iproute2, hosts  # noqa: F401

ROLE = r"""
import sys, threading, time, zenoh
from dat_runtime.transport.zenoh_transport import make_config

role, ep, count, size, rate = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:6])
session = zenoh.open(make_config(mode="client", connect=[ep], lease_ms=3000))
closed = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), closed.set()), daemon=True).start()
if role == "sub":
    got = []
    sub = session.declare_subscriber("hold/x", lambda sample: got.append(len(sample.payload)))
    print("READY", flush=True)
    while len(got) < count and not closed.wait(0.05):
        pass
    print(len(got), flush=True)
    closed.wait()
else:
    pub = session.declare_publisher("hold/x", congestion_control=zenoh.CongestionControl.BLOCK)
    while not pub.matching_status.matching:
        time.sleep(0.05)
    time.sleep(1.0)  # both subscribers' declarations have reached the router
    print("PUBLISHING", flush=True)
    t0, payload = time.monotonic(), bytes(size)
    for n in range(count):
        pub.put(payload)
        time.sleep(max(0.0, t0 + (n + 1) / rate - time.monotonic()))
    print("DONE", flush=True)
    closed.wait()
session.close()
"""


def _role(ns: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-c", ROLE, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_a_subscriber_cut_off_costs_the_others_nothing(hosts: dict[str, str]) -> None:  # noqa: F811
    ep = f"tcp/{SUBNET}.{HOSTS['router']}:7447"
    count, size, rate = 2000, 8000, 200  # 1.6 MB/s: the cut-off session's queue fills at once
    args = [ep, str(count), str(size), str(rate)]
    procs: list[subprocess.Popen[str]] = []
    try:
        under = ("ip", "netns", "exec", hosts["router"])
        router = start(
            "router", "--listen", ep, "--announce", under=under, env={"RUST_LOG": "error"}
        )
        procs.append(router)
        assert router.stdout.readline().strip() == "READY", router.stderr.read()
        live, cut = _role(hosts["a1"], "sub", *args), _role(hosts["a2"], "sub", *args)
        procs += [live, cut]
        for sub in (live, cut):
            assert sub.stdout.readline().strip() == "READY", sub.stderr.read()
        publisher = _role(hosts["a0"], "pub", *args)
        procs.append(publisher)
        assert publisher.stdout.readline().strip() == "PUBLISHING", publisher.stderr.read()
        _ip("-n", hosts["a2"], "link", "set", "eth0", "down")
        assert publisher.stdout.readline().strip() == "DONE", publisher.stderr.read()
        received = Lines(live.stdout)
        if not received.wait_for(lambda line: line.strip().isdigit(), 30):
            live.stdin.close()  # it says how many it got
            received.wait_for(lambda line: line.strip().isdigit(), 10)
        got = int(received.text().split()[-1])
    finally:
        for p in procs[1:]:
            if p.stdin and not p.stdin.closed:
                p.stdin.close()
        stop(*procs, grace_s=10)
    log = router.stdout.read()  # Zenoh's log (RUST_LOG) after READY
    assert UNRESPONSIVE in log, log  # the router did close the session it could not reach
    assert got == count, (got, log[-2000:])
