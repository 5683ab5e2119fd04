"""Bad input from the network: a rogue process floods the agents' keys during a lockstep run.

Garbage, truncated payloads, NaN values, replays of real messages and payloads whose sender id does
not match their key are all counted and discarded, and the run's trace is still exactly the
simulator's for the same seed.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import zenoh

from dat_runtime.errors import CodecError, ConfigError
from dat_runtime.sim import simulate
from dat_runtime.transport import codec, keys
from dat_runtime.transport.loopback import free_tcp_ports, loopback
from dat_runtime.transport.zenoh_transport import make_config

from .conftest import paper
from .helpers import cli, flood, trace


def test_rogue_publisher_changes_nothing(tmp_path: Path) -> None:
    run, steps, n = "rogue", 400, 10
    rid = codec.run_id(run)
    (port,) = free_tcp_ports(1)
    sent = {"garbage": 0, "truncated": 0, "nan": 0, "spoofed": 0, "replayed": 0}
    replay: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    with zenoh.open(make_config(listen=[loopback(port)])) as session:

        def record(sample: zenoh.Sample) -> None:  # real predictions, to replay later
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            try:  # this session hears its own garbage too: keep only the agents' real messages
                codec.decode_prediction(
                    payload, run=rid, sender=keys.agent_of(key, run), step=steps, window=steps, n=n
                )
            except (CodecError, ConfigError):
                return
            with lock:
                replay.append((key, payload))
                del replay[:-200]

        sub = session.declare_subscriber(keys.all_predicted(run), record)
        pubs = {i: session.declare_publisher(keys.predicted(run, i)) for i in range(4)}
        rng = np.random.default_rng(3)

        def rogue(_: int) -> None:
            for i, pub in pubs.items():
                step = int(rng.integers(0, steps))
                good = codec.encode_prediction(rid, i, step, rng.normal(size=n))
                pub.put(rng.bytes(int(rng.integers(0, 200))))
                pub.put(good[: int(rng.integers(1, len(good)))])
                nan = np.full(n, np.nan)
                pub.put(codec.encode_prediction(rid, i, step, nan))
                pub.put(codec.encode_prediction(rid, (i + 1) % 4, step, rng.normal(size=n)))
                for name in ("garbage", "truncated", "nan", "spoofed"):
                    sent[name] += 1
            with lock:
                old = replay[-40:-20]  # messages of a few steps ago
            for key, payload in old:
                session.put(key, payload)
                sent["replayed"] += 1

        try:
            with flood(rogue, pause_s=0.001):
                out = tmp_path / "attacked"
                res = cli(
                    "run",
                    "--steps",
                    str(steps),
                    "--seed",
                    "8",
                    "--set",
                    f"runtime.run='{run}'",
                    "--connect",
                    loopback(port),
                    "--out",
                    str(out),
                )
        finally:
            sub.undeclare()
    assert res.returncode == 0, res.stderr
    assert min(sent.values()) > 50, sent
    x = trace(out, steps)["x"]
    sim = simulate(paper(), trials=1, steps=steps, seed=8)
    np.testing.assert_allclose(x, sim.x[:, 0], atol=1e-9, rtol=0)
    net = json.loads((out / "summary.json").read_text())["network"]["per_agent"]
    assert sum(net["invalid"]) > 100  # garbage, truncated, NaN and spoofed payloads were seen
    assert sum(net["late"]) > 100  # the replays of closed steps
    assert sum(net["lost"]) == 0  # and no real message was lost because of them
