"""Bare lockstep exchange over Zenoh: the transport's ceiling, with no algorithm in the loop.

K agent processes (started with :mod:`subprocess`, never forked) on a path graph 0–1–…–(K−1),
each a :class:`~dat_runtime.transport.zenoh_transport.ZenohTransport` peer on loopback.  Per step
every agent publishes a prediction-sized payload (n float64 plus the 40-byte header, encoded and
validated by the real codec) and waits for its neighbours' step-m payloads.  Reported: steps/s
(of the slowest agent: in lockstep they all run at its pace) and resident memory per process
after the run.

Run ``python bench/bench_exchange.py`` for the standard table (K=4 with n=10 and n=100, K=16 with
n=10).  A later benchmark measures the bare rate in the same run with::

    from bench.bench_exchange import bare_exchange     # from the repository root
    base = bare_exchange(k=4, n=10).steps_per_s

Everything is bounded: children that are not done by ``timeout_s`` are killed, and every child
is killed and reaped before :func:`bare_exchange` returns or raises.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

__all__ = ["ExchangeResult", "bare_exchange", "main"]

WARMUP = 100  # untimed steps before the clock starts


@dataclass(frozen=True)
class ExchangeResult:
    """Outcome of one bare exchange."""

    k: int
    n: int
    steps: int
    steps_per_s: float  # the slowest agent's rate
    steps_per_s_median: float
    rss_mb: tuple[float, ...]  # resident memory of each agent process after the run
    lost: int  # network losses over all links (0 expected)
    cpu_us_per_step: tuple[float, ...] = ()  # each agent's main-thread CPU time per step

    def row(self) -> str:
        """One line of the results table."""
        rss = statistics.mean(self.rss_mb)
        return (
            f"K={self.k:<3d} n={self.n:<4d} steps={self.steps:<6d} "
            f"{self.steps_per_s:8.0f} steps/s (median agent {self.steps_per_s_median:.0f})  "
            f"RSS {rss:.1f} MB/process (max {max(self.rss_mb):.1f})  lost={self.lost}  "
            f"main thread {statistics.mean(self.cpu_us_per_step):.0f} µs CPU/step"
        )


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _child(argv: list[str]) -> int:
    import numpy as np

    from dat_runtime.transport.loopback import loopback
    from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config

    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", type=int, required=True)
    ap.add_argument("--k", type=int, required=True)
    ap.add_argument("--n", type=int, required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--ports", required=True)
    ap.add_argument("--run", required=True)
    a = ap.parse_args(argv)
    ports = [int(p) for p in a.ports.split(",")]
    i = a.agent
    neighbours = [j for j in (i - 1, i + 1) if 0 <= j < a.k]
    config = make_config(
        listen=[loopback(ports[i])],
        connect=[loopback(ports[i - 1])] if i > 0 else [],
        lease_ms=1000,
    )
    payload = np.linspace(0.0, 1.0, a.n) + i
    with ZenohTransport.open(
        config,
        run=a.run,
        agent=i,
        neighbours=neighbours,
        n=a.n,
        timeout=10.0,
    ) as t:
        t.wait_ready(60)
        for m in range(WARMUP):
            t.publish(m, payload)
            t.collect(m)
        start, cpu0 = time.perf_counter(), time.thread_time()
        for m in range(WARMUP, WARMUP + a.steps):
            t.publish(m, payload)
            t.collect(m)
        elapsed = time.perf_counter() - start
        cpu = 1e6 * (time.thread_time() - cpu0) / a.steps
        lost = sum(c.lost for c in t.counters().values())
        rss = _rss_mb()
        # stay until the neighbours are done too, so none sees this agent vanish mid-run
        t.publish(WARMUP + a.steps, payload)
        t.collect(WARMUP + a.steps)
    report = {"agent": i, "rate": a.steps / elapsed, "rss_mb": rss, "lost": lost, "cpu_us": cpu}
    print(json.dumps(report))
    return 0


def bare_exchange(
    k: int,
    n: int,
    steps: int | None = None,
    *,
    timeout_s: float = 120.0,
) -> ExchangeResult:
    """Run one bare exchange of ``k`` processes with ``n``-stage payloads; see the module doc.

    ``steps`` defaults to a count that takes a few seconds on a small machine.  The transport has
    its defaults, as in an agent process: the comparison with ``dat-runtime run`` is like for like.
    """
    from dat_runtime.transport.loopback import free_tcp_ports

    if k < 2:
        raise ValueError("a bare exchange needs k >= 2 agents")
    if steps is None:
        steps = max(500, 12_000 // k)
    ports = free_tcp_ports(k)
    run = f"bench{os.getpid()}x{time.monotonic_ns()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child"]
    args = [
        "--k",
        str(k),
        "--n",
        str(n),
        "--steps",
        str(steps),
        "--ports",
        ",".join(map(str, ports)),
        "--run",
        run,
    ]
    children: list[subprocess.Popen[str]] = []
    try:
        for i in range(k):
            children.append(
                subprocess.Popen(
                    [*cmd, "--agent", str(i), *args],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env=env,
                )
            )
        end = time.monotonic() + timeout_s
        reports = []
        for p in children:
            out, err = p.communicate(timeout=max(0.1, end - time.monotonic()))
            if p.returncode != 0:
                raise RuntimeError(f"bench agent failed (exit {p.returncode}): {err.strip()}")
            reports.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in children:
            if p.poll() is None:
                p.kill()
        for p in children:
            try:
                p.communicate(timeout=10)
            except (subprocess.TimeoutExpired, ValueError):
                pass
    rates = [r["rate"] for r in reports]
    return ExchangeResult(
        k=k,
        n=n,
        steps=steps,
        steps_per_s=min(rates),
        steps_per_s_median=statistics.median(rates),
        rss_mb=tuple(r["rss_mb"] for r in reports),
        lost=sum(r["lost"] for r in reports),
        cpu_us_per_step=tuple(r["cpu_us"] for r in reports),
    )


STANDARD = ((4, 10), (4, 100), (16, 10))


def main(argv: list[str] | None = None) -> int:
    """Print the standard table (or one ``--k``/``--n`` case)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return _child(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, help="number of agent processes (default: standard table)")
    ap.add_argument("--n", type=int, default=10, help="stages per payload")
    ap.add_argument("--steps", type=int, help="timed steps per case")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per case")
    a = ap.parse_args(argv)
    cases = [(a.k, a.n)] if a.k else list(STANDARD)
    print(f"bare lockstep exchange over Zenoh, path graph, {os.cpu_count()} cores")
    for k, n in cases:
        print(bare_exchange(k, n, a.steps, timeout_s=a.timeout).row(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
