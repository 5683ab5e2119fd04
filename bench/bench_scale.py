"""Scale of the networked runtime: pooled agents (``run --agents-per-process K``) on one host.

    python bench/bench_scale.py            # the whole table (several minutes)
    python bench/bench_scale.py --quick    # fewer steps, fewer cases
    python bench/bench_scale.py --n1000    # only the N = 1,000, K = 250 cases (add --quick)
    python bench/bench_scale.py --parts    # the parts of a pooled process's step, each alone

Every case is a real ``dat-runtime run`` over Zenoh on a random geometric graph of N agents
(about 10 neighbours each, n = 10 stages, the paper's drop rate), its agents cut into slices of
at most K consecutive ids (a geometric graph numbers its agents by x coordinate: the slices are
strips).  Printed per case: agent·steps/s (the slowest process's steady steps/s × N), the main
thread's CPU time per step of each agent process, and the resident memory of all processes of the
run together (agents, monitor, launcher: the largest sum seen while it ran, from ``/proc``).

In the same run:

- the reference, N = 32 single-agent processes (K = 1), as the runtime ran before pools;
- the bare pooled exchange of each N = 1,000 case (K = 250 and 500): the same processes, the
  same slices, the same subscriptions (each process subscribes to the keys of its agents' remote
  neighbours only), one prediction-sized put per hosted agent per step, no algorithm, no monitor;
  and the run's ratio to it, with the samples taken from FIFO channels read by the main thread
  (as the runtime's pools read them), and at K = 250 also with a Python callback per sample (as
  issue 16's probe of the exchange did);
- the realtime clock at N = 1,000 with a 100 ms period: losses (neighbour messages not in by the
  deadline, from ``summary.json``) and overruns;
- the monitor at N = 1,000: CPU time per step, resident memory over the run (a quarter, half,
  three quarters, the end), whether it wrote a complete results directory.

``--parts`` runs no ``dat-runtime run``: for each slice of N = 1,000, K = 250 it measures in this
process, alone, the main thread's CPU per step of each part of a pooled process's step (the
prediction, the decision, the neighbour rules, the decoding, the telemetry, the K puts, the R
reads: :func:`step_parts`), and the sum against the bare exchange's own work (the puts and the
reads).

Targets (issue 16): ≥ 20,000 agent·steps/s at N = 1,000 lockstep, about 10× the 32 single-agent
processes; ≥ 0.5× the bare pooled exchange; all processes < 1.5 GB resident.  The machine's load
(``os.getloadavg``) is printed with the figures: on a shared 2-core host they move with it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dat_runtime import config  # noqa: E402
from dat_runtime.core.params import Params  # noqa: E402
from dat_runtime.transport import codec  # noqa: E402
from dat_runtime.transport.ids import slices  # noqa: E402

_AGENT = re.compile(
    r"agent (\d+): (\d+) steps at ([\d.]+) steps/s \((\d+) µs CPU per step in the main thread, "
    r"(\d+) over all threads\)"
)
STAGES = 10
WIRE_HEADER = codec.HEADER_SIZE


def geometric(n_agents: int) -> list[str]:
    """Overrides of a connected geometric graph of ``n_agents`` with about 10 neighbours each."""
    radius = min(1.5, math.sqrt(10.0 / (math.pi * n_agents)))
    while True:
        sets = [
            f"graph={{kind='geometric', agents={n_agents}, radius={radius:.4f}, seed=2}}",
            f"algorithm.stages={STAGES}",
            "algorithm.epsilon=0.02",
            "algorithm.allow_inadmissible=true",
            "reference.initial={kind='uniform', low=0.0, high=10.0, seed=7}",
            "reference.input={kind='zero'}",
        ]
        try:
            config.resolve(config.load(None, sets))
            return sets
        except Exception:  # disconnected: a slightly larger radius
            radius *= 1.15


def params_of(sets: list[str]) -> Params:
    return config.resolve(config.load(None, sets))


# -- /proc sampling ------------------------------------------------------------------------------


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        out.extend(int(k) for k in kids)
        todo.extend(int(k) for k in kids)
    return out


def _rss_mb(pid: int, key: str = "VmRSS") -> float:
    """A process's resident memory in MB: all of it (VmRSS), or its anonymous part (RssAnon),
    which leaves out file pages such as the monitor's file-backed trace."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{key}:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


@dataclass
class Samples:
    """What a sampler thread saw of a run's processes, every ``every`` seconds."""

    total_rss_mb: float = 0.0  # the largest sum over all processes
    monitor_rss: list[tuple[float, float]] = field(default_factory=list)  # (t, MB)
    monitor_anon: list[float] = field(default_factory=list)  # RssAnon MB, at the same times
    monitor_cpu_s: float = float("nan")  # the last seen
    monitor_cpu_running_s: float = float("nan")  # the last seen while agent processes ran
    # (t, CPU s) of the monitor while agent processes ran: its start-up is in the first samples
    monitor_cpu_running: list[tuple[float, float]] = field(default_factory=list)
    agents_cpu_s: dict[int, float] = field(default_factory=dict)

    def monitor_steady_cpu_s_per_s(self) -> float:
        """The monitor's CPU seconds per second over the middle half of the time the agent
        processes ran (its start-up and its last batches left out): its ingest rate."""
        pts = self.monitor_cpu_running
        if len(pts) < 4:
            return float("nan")
        t_first, t_last = pts[0][0], pts[-1][0]
        lo = t_first + (t_last - t_first) / 4
        hi = t_first + 3 * (t_last - t_first) / 4
        mid = [(t, c) for t, c in pts if lo <= t <= hi]
        if len(mid) < 2 or mid[-1][0] <= mid[0][0]:
            return float("nan")
        return (mid[-1][1] - mid[0][1]) / (mid[-1][0] - mid[0][0])


def sample(root: int, done: threading.Event, into: Samples, every: float = 0.5) -> None:
    t0 = time.monotonic()
    while not done.wait(every):
        pids = [root, *_descendants(root)]
        into.total_rss_mb = max(into.total_rss_mb, sum(_rss_mb(p) for p in pids))
        argvs = {p: _cmdline(p) for p in pids}
        agents = [p for p, a in argvs.items() if "agent" in a and "dat_runtime" in a]
        for p in agents:
            into.agents_cpu_s[p] = _cpu_s(p)
        for p, argv in argvs.items():
            if "monitor" in argv and "dat_runtime" in argv:
                into.monitor_rss.append((time.monotonic() - t0, _rss_mb(p)))
                into.monitor_anon.append(_rss_mb(p, "RssAnon"))
                into.monitor_cpu_s = _cpu_s(p)
                if agents:
                    into.monitor_cpu_running_s = into.monitor_cpu_s
                    into.monitor_cpu_running.append((time.monotonic() - t0, into.monitor_cpu_s))


# -- one run -------------------------------------------------------------------------------------


@dataclass
class RunResult:
    n_agents: int
    k: int
    processes: int
    steps_per_s: float  # the slowest process's
    cpu_us_per_step: list[float]  # per process, main thread
    all_cpu_us_per_step: list[float]  # per process, every thread (after the warm-up)
    samples: Samples
    summary: dict
    elapsed_s: float

    @property
    def agent_steps_per_s(self) -> float:
        return self.steps_per_s * self.n_agents


def run_case(
    n_agents: int, k: int, steps: int, clock: str = "lockstep", period_ms: float = 100.0
) -> RunResult:
    sets = geometric(n_agents)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r"
        cmd = [sys.executable, "-m", "dat_runtime", "run", "--steps", str(steps), "--seed", "3"]
        cmd += ["--agents-per-process", str(k), "--clock", clock, "--out", str(out)]
        if clock == "realtime":
            cmd += ["--period-ms", str(period_ms)]
        for s in [*sets, "runtime.ready_timeout_s=300"]:
            cmd += ["--set", s]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        samples, done = Samples(), threading.Event()
        thread = threading.Thread(target=sample, args=(proc.pid, done, samples), daemon=True)
        thread.start()
        try:
            _, stderr = proc.communicate(timeout=1800)
        finally:
            done.set()
            thread.join()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        elapsed = time.monotonic() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"run N={n_agents} K={k} failed:\n{stderr[-3000:]}")
        summary = json.loads((out / "summary.json").read_text())
    rows = [m.groups() for m in _AGENT.finditer(stderr)]
    processes = len(slices(n_agents, k))
    if len(rows) != processes:
        raise RuntimeError(f"expected {processes} agent process reports:\n{stderr[-3000:]}")
    return RunResult(
        n_agents,
        k,
        processes,
        min(float(r[2]) for r in rows),
        [float(r[3]) for r in rows],
        [float(r[4]) for r in rows],
        samples,
        summary,
        elapsed,
    )


# -- the bare pooled exchange --------------------------------------------------------------------


def _worker(spec: dict) -> None:
    """One process of the bare exchange: its agents' puts, its remote neighbours' keys."""
    import struct

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", json.dumps([spec["listen"]]))
    conf.insert_json5("connect/endpoints", json.dumps(spec["connect"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    mine, remote, steps = spec["ids"], spec["remote"], spec["steps"]
    heard: dict[int, set[int]] = {}
    cond = threading.Condition()

    def on(j: int):
        def cb(sample: zenoh.Sample) -> None:
            step = struct.unpack_from("<Q", sample.payload.to_bytes(), 24)[0]
            with cond:
                heard.setdefault(step, set()).add(j)
                if len(heard[step]) >= len(remote):
                    cond.notify()

        return cb

    # "callbacks": each sample handed to Python on Zenoh's receiving thread, as the exchange
    # issue 16 measured; "channels": each subscriber a FIFO channel that the main thread reads,
    # as the runtime's pools do (transport.pooled)
    channels = spec["delivery"] == "channels"
    handler = (
        (lambda j: zenoh.handlers.FifoChannel(4096))
        if channels
        else (lambda j: zenoh.handlers.Callback(on(j), indirect=False))
    )
    subs = [
        (j, session.declare_subscriber(f"bench/agent/{j}/predicted", handler(j))) for j in remote
    ]

    def heard_all(m: int, timeout: float) -> bool:
        if not channels:
            with cond:
                return cond.wait_for(lambda: len(heard.get(m, ())) >= len(remote), timeout=timeout)
        end, poll = time.monotonic() + timeout, 0.0002
        while True:
            for j, sub in subs:
                while (sample := sub.try_recv()) is not None:
                    step = struct.unpack_from("<Q", sample.payload.to_bytes(), 24)[0]
                    heard.setdefault(step, set()).add(j)
            if len(heard.get(m, ())) >= len(remote):
                return True
            if time.monotonic() > end:
                return False
            time.sleep(poll)

    block = zenoh.CongestionControl.BLOCK
    pubs = [
        session.declare_publisher(f"bench/agent/{i}/predicted", congestion_control=block)
        for i in mine
    ]
    body = struct.pack(f"<{STAGES}d", *([0.5] * STAGES))

    def put(m: int) -> None:
        for i, pub in zip(mine, pubs, strict=True):
            hdr = struct.pack("<4sBBHIIQQII", b"DATR", 1, 1, 0, i, STAGES, 0, m, STAGES, 0)
            pub.put(hdr + body)

    t0 = cpu0 = None
    warm = min(50, steps // 5)
    for m in range(steps):
        if m == warm:
            t0, cpu0 = time.perf_counter(), time.thread_time()
        put(m)
        waited = 0.0
        while True:
            ok = heard_all(m, 0.5)
            with cond:
                heard.pop(m - 3, None)
            if ok:
                break
            # a put made before a remote subscriber existed is lost: the last two steps are put
            # again (only while the exchange starts; receivers count each sender once per step)
            waited += 0.5
            if waited > 30:
                raise SystemExit(f"step {m}: remote neighbours silent")
            if m > 0:
                put(m - 1)
            put(m)
    dt, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
    print(json.dumps({"steps_per_s": (steps - warm) / dt, "cpu_us": 1e6 * cpu / (steps - warm)}))
    sys.stdout.flush()
    time.sleep(1.0)  # the others may still need this process's last puts
    for e in [*(sub for _, sub in subs), *pubs]:
        e.undeclare()
    session.close()


def bare_pooled(
    n_agents: int, k: int, steps: int, delivery: str = "channels"
) -> tuple[float, list[float]]:
    """(the slowest process's steps/s, main-thread CPU µs per step of each) of the bare
    exchange over the slices and subscriptions of ``run --agents-per-process k``; ``delivery``:
    "channels" (FIFO channels read by the main thread, as the runtime) or "callbacks" (a Python
    callback per sample on Zenoh's receiving thread)."""
    from dat_runtime.transport.loopback import free_tcp_ports, loopback

    params = params_of(geometric(n_agents))
    hosts = slices(n_agents, k)
    host_of = {j: p for p, ids in enumerate(hosts) for j in ids}
    ports = free_tcp_ports(len(hosts))
    procs = []
    try:
        for p, ids in enumerate(hosts):
            near = {j for i in ids for j, _ in params.neighbours(i)} - set(ids)
            lower = sorted({host_of[j] for j in near if host_of[j] < p})
            spec = {
                "ids": list(ids),
                "remote": sorted(near),
                "steps": steps,
                "listen": loopback(ports[p]),
                "connect": [loopback(ports[q]) for q in lower],
                "delivery": delivery,
            }
            procs.append(
                subprocess.Popen(
                    [sys.executable, __file__, "--worker", json.dumps(spec)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )
        results = []
        for proc in procs:
            out, err = proc.communicate(timeout=900)
            if proc.returncode != 0:
                raise RuntimeError(f"bare exchange worker failed:\n{err[-2000:]}")
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return min(r["steps_per_s"] for r in results), [r["cpu_us"] for r in results]


# -- one process's step, part by part, alone ----------------------------------------------------


def step_parts(n_agents: int = 1000, k: int = 250, steps: int = 2000) -> list[dict[str, float]]:
    """Main-thread CPU µs per step of each part of a pooled process's step, for each slice of
    ``run --agents-per-process k``, measured alone in this process (no other process running):
    ``predict`` and ``decide`` (:class:`PoolCore`, every remote prediction delivered), ``rules``
    (the neighbour state machine over the R remote neighbours, every message in step: R
    ``message_decoded``, a tick, the end), ``decode`` (``codec.decode_predictions`` of R
    payloads), ``telemetry`` (one batch of 50 steps of every hosted agent built, per step),
    ``puts`` (the K puts of a step, a second session over loopback subscribed to the keys the
    other slices subscribe to), ``reads`` (R samples taken from FIFO channels, ``try_recv`` and
    ``to_bytes`` as the pool's collect does)."""
    import numpy as np
    import zenoh
    from threadpoolctl import threadpool_limits

    from dat_runtime.runtime.pool_core import PoolCore
    from dat_runtime.transport.neighbours import Neighbours
    from dat_runtime.transport.pooled import telemetry_payloads

    threadpool_limits(1, user_api="blas")
    params = params_of(geometric(n_agents))
    hosts = slices(n_agents, k)
    near = [sorted({j for i in ids for j, _ in params.neighbours(i)} - set(ids)) for ids in hosts]
    watched = {j for r in near for j in r}  # the agents some other slice subscribes to
    clock = time.thread_time
    out = []
    for p, ids in enumerate(hosts):
        core = PoolCore(params, list(ids), 3)
        r_count, n = len(core.remote), params.stages
        remote = np.random.default_rng(p).random((r_count, n))
        present = np.ones(r_count, dtype=bool)
        t = dict.fromkeys(("predict", "decide"), 0.0)
        for m in range(steps + 50):
            a = clock()
            core.predict(m)
            b = clock()
            core.decide_and_apply(m, remote, present)
            if m >= 50:
                t["predict"] += b - a
                t["decide"] += clock() - b
        rules = Neighbours(core.remote, run_id=1, n=n, now=0.0, timeout=5.0)
        for j in core.remote:
            rules.token_back(j, 0.0)
        values = np.zeros(n)
        a = clock()
        for m in range(steps):
            rules.begin(m, m * 0.01)
            for j in core.remote:
                rules.message_decoded(j, m, values, m * 0.01)
            rules.tick(m * 0.01)
            rules.end()
        t["rules"] = clock() - a
        payloads = [codec.encode(codec.Kind.PREDICTION, 1, j, 0, n, values) for j in core.remote]
        a = clock()
        for _ in range(steps):
            codec.decode_predictions(payloads, list(core.remote), run=1, step=0, window=2**62, n=n)
        t["decode"] = clock() - a
        batch, links = 50, len(core.link_sender)
        records = np.zeros((batch, len(ids), n + 2))
        a = clock()
        for _ in range(steps // batch):
            telemetry_payloads(
                1,
                list(ids),
                n,
                0,
                records,
                np.zeros((len(ids), 5)),
                np.zeros((links, 3)),
                core.degree,
            )
        t["telemetry"] = clock() - a
        t["puts"], per_read = _puts_and_reads(zenoh, list(ids), watched, steps, n)
        row = {name: 1e6 * v / steps for name, v in t.items()}
        row["reads"] = 1e6 * per_read * r_count  # the R remote predictions of a step
        out.append({"ids": f"{ids[0]}-{ids[-1]}", "remote": r_count} | row)
    return out


def _puts_and_reads(zenoh, ids: list[int], watched: set[int], steps: int, n: int):
    """(seconds of the ``steps`` × K puts, seconds per sample read) on two sessions over
    loopback: the publishing one, and one subscribed to the ``watched`` ids among ``ids``."""
    from dat_runtime.transport.loopback import free_tcp_ports, loopback
    from dat_runtime.transport.zenoh_transport import make_config

    where = [loopback(free_tcp_ports(1)[0])]
    a_session = zenoh.open(make_config(listen=where))  # the runtime's sessions' settings
    b_session = zenoh.open(make_config(connect=where))
    try:
        block = zenoh.CongestionControl.BLOCK
        pubs = [
            a_session.declare_publisher(f"bench/agent/{i}/predicted", congestion_control=block)
            for i in ids
        ]
        subs = [
            b_session.declare_subscriber(
                f"bench/agent/{i}/predicted", zenoh.handlers.FifoChannel(1 << 16)
            )
            for i in ids
            if i in watched
        ]
        time.sleep(1.0)  # the declarations reach the other session
        size = WIRE_HEADER + 8 * n
        data = bytes(size * len(ids))
        clock = time.thread_time
        put_s = read_s = 0.0
        samples = 0
        for _ in range(steps):
            a = clock()
            for r, pub in enumerate(pubs):
                pub.put(data[r * size : (r + 1) * size])
            put_s += clock() - a
            if subs:
                time.sleep(0.0005)
                a = clock()
                for sub in subs:
                    while (sample := sub.try_recv()) is not None:
                        sample.payload.to_bytes()
                        samples += 1
                read_s += clock() - a
        for e in [*pubs, *subs]:
            e.undeclare()
    finally:
        a_session.close()
        b_session.close()
    return put_s, read_s / max(samples, 1)


_PARTS = ("predict", "decide", "rules", "decode", "telemetry", "puts", "reads")

# -- what the wire carries -----------------------------------------------------------------------


def wire_bytes_per_agent_step(n_agents: int, k: int, telemetry_every: int = 50) -> dict:
    """Bytes put on the network per agent·step, from the payload sizes: a prediction (40 + 8n)
    to each other process hosting a neighbour, a telemetry batch (40 + 8(B(n + 2) + 5 + 3d)) to
    the monitor every B steps."""
    params = params_of(geometric(n_agents))
    hosts = slices(n_agents, k)
    host_of = {j: p for p, ids in enumerate(hosts) for j in ids}
    pred = WIRE_HEADER + 8 * STAGES
    copies = 0
    tel = 0.0
    for i in range(n_agents):
        nbrs = params.neighbours(i)
        copies += len({host_of[j] for j, _ in nbrs} - {host_of[i]})
        tel += (WIRE_HEADER + 8 * (telemetry_every * (STAGES + 2) + 5 + 3 * len(nbrs))) / (
            telemetry_every
        )
    return {
        "prediction_copies": copies / n_agents,
        "predictions": pred * copies / n_agents,
        "telemetry": tel / n_agents,
        "degree": sum(len(params.neighbours(i)) for i in range(n_agents)) / n_agents,
    }


# -- the table -----------------------------------------------------------------------------------


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.1f}/{five:.1f} (1/5 min) on {os.cpu_count()} cores"


def _row(r: RunResult) -> str:
    cpu = statistics.mean(r.cpu_us_per_step)
    per_agent = cpu / (r.n_agents / r.processes)
    steps = r.summary["steps"]
    # every thread of every agent process (Zenoh's too), the last seen before each exited
    total = 1e6 * sum(r.samples.agents_cpu_s.values()) / (steps * r.n_agents)
    steady = (
        f", all threads after warm-up {statistics.mean(r.all_cpu_us_per_step):7.0f} µs/step/process"
        if r.all_cpu_us_per_step
        else ""
    )
    return (
        f"N={r.n_agents:<5d} K={r.k:<4d} P={r.processes:<3d} {r.agent_steps_per_s:9.0f} "
        f"agent·steps/s ({r.steps_per_s:6.1f} steps/s)  main-thread CPU {cpu:7.0f} µs/step/"
        f"process ({per_agent:5.1f} µs/agent·step){steady}, all threads with start-up {total:5.1f} "
        f"µs/agent·step  "
        f"RSS all {r.samples.total_rss_mb:7.0f} MB  [{_load()}]"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and cases")
    ap.add_argument(
        "--n1000",
        action="store_true",
        help="only N = 1,000, K = 250: lockstep, its bare exchange, the monitor, realtime",
    )
    ap.add_argument(
        "--parts",
        action="store_true",
        help="only the parts of a pooled process's step at N = 1,000, K = 250, each alone",
    )
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(json.loads(args.worker))
        return
    if args.parts:
        print(f"start: {_load()}", flush=True)
        for row in step_parts(steps=500 if args.quick else 2000):
            work = sum(v for name, v in row.items() if name not in ("ids", "remote"))
            bare = row["puts"] + row["reads"]
            print(
                f"agents {row['ids']} (R={row['remote']}): "
                + " ".join(f"{name} {row[name]:.0f}" for name in _PARTS)
                + f" µs/step; all {work:.0f}, the bare exchange's (puts, reads) {bare:.0f}: "
                f"{work / bare:.2f}×  [{_load()}]",
                flush=True,
            )
        return
    q = args.quick
    steps_big = 300 if q else 1000
    cases = [(4, 1), (4, 4), (32, 1), (32, 8), (32, 32), (100, 25), (100, 100), (1000, 250)]
    if not q and not args.n1000:
        cases.insert(-1, (1000, 500))
    if args.n1000:
        cases = [(1000, 250)]
    print(f"start: {_load()}", flush=True)
    results: dict[tuple[int, int], RunResult] = {}
    for n_agents, k in cases:
        steps = steps_big if n_agents == 1000 else (300 if q else 1000)
        results[n_agents, k] = r = run_case(n_agents, k, steps)
        print(_row(r), flush=True)
    big, ref = results[1000, 250], results.get((32, 1))
    for k in sorted(k for n_agents, k in results if n_agents == 1000):
        r = results[1000, k]
        against = (
            f" = {r.agent_steps_per_s / ref.agent_steps_per_s:.1f}× the 32 single-agent "
            f"processes ({ref.agent_steps_per_s:.0f})"
            if ref is not None
            else ""
        )
        print(f"\nN=1000 K={k}: {r.agent_steps_per_s:.0f} agent·steps/s{against}", flush=True)
        # the exchange read as the runtime reads it, and (K = 250) with a callback per sample
        for delivery in ("channels", "callbacks") if k == 250 else ("channels",):
            bare, bare_cpu = bare_pooled(1000, k, 300 if q else 600, delivery)
            print(
                f"bare pooled exchange K={k}, {delivery}: {bare:.1f} steps/s = "
                f"{bare * 1000:.0f} agent·steps/s (main-thread CPU "
                f"{statistics.mean(bare_cpu):.0f} µs/step/process); "
                f"run/bare = {r.steps_per_s / bare:.2f}  [{_load()}]",
                flush=True,
            )
    mon = big.samples
    rss = [m for _, m in mon.monitor_rss]
    quarters = [rss[min(len(rss) - 1, int(f * len(rss)))] for f in (0.25, 0.5, 0.75)] + rss[-1:]
    anon = mon.monitor_anon
    anon_q = [anon[min(len(anon) - 1, int(f * len(anon)))] for f in (0.25, 0.5, 0.75)] + anon[-1:]
    s = big.summary
    ingest = mon.monitor_cpu_running_s
    steady = 1e3 * mon.monitor_steady_cpu_s_per_s() / big.steps_per_s  # ms per step
    print(
        f"monitor at N=1000 ({steps_big} steps): CPU while the agents ran "
        f"{1e3 * ingest / steps_big:.1f} ms/step ({1e6 * ingest / (steps_big * 1000):.1f} µs per "
        f"agent·step, its start-up included); steady ingest over the middle half of the run "
        f"{steady:.1f} ms/step ({steady:.1f} µs per agent·step); "
        f"CPU in all {mon.monitor_cpu_s:.0f} s (writing the results: "
        f"{mon.monitor_cpu_s - ingest:.0f} s); RSS at "
        f"¼ ½ ¾ end of the run {' '.join(f'{x:.0f}' for x in quarters)} MB (anonymous "
        f"{' '.join(f'{x:.0f}' for x in anon_q)} MB); results complete: "
        f"{s.get('complete')}, missing telemetry {s.get('network', {}).get('missing_telemetry')}",
        flush=True,
    )
    for n_agents, k in [(1000, 250)] if args.n1000 else [(1000, 250), (100, 25), (32, 1)]:
        w = wire_bytes_per_agent_step(n_agents, k)
        print(
            f"wire N={n_agents} K={k}: mean degree {w['degree']:.1f}, a prediction goes to "
            f"{w['prediction_copies']:.2f} other processes: {w['predictions']:.0f} B + telemetry "
            f"{w['telemetry']:.0f} B per agent·step",
            flush=True,
        )
    rt_steps = 150 if q else 300
    rt = run_case(1000, 250, rt_steps, clock="realtime", period_ms=100.0)
    print(_row(rt), flush=True)
    per = rt.summary["network"]["per_agent"]
    lost, late, received = sum(per["lost"]), sum(per["late"]), sum(per["received"])
    print(
        f"realtime N=1000 K=250 period 100 ms, {rt_steps} steps: lost {lost} of "
        f"{lost + received} neighbour messages ({lost / max(1, lost + received):.2%}), late "
        f"{late}; {rt.steps_per_s:.1f} steps/s; RSS all {rt.samples.total_rss_mb:.0f} MB  "
        f"[{_load()}]",
        flush=True,
    )


if __name__ == "__main__":
    main()
