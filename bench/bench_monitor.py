"""The monitor's ingest: CPU per agent·step, and its memory over a long run.

    python bench/bench_monitor.py             # N = 32, 100, 1,000, then the long run's memory
    python bench/bench_monitor.py --live      # also a real N = 1,000 run (bench_scale.run_case)

Replay: telemetry payloads as the agents send them (batches of ``runtime.telemetry_every`` = 50
steps per agent, n = 10 stages, cumulative counters, on each agent's telemetry key) go through
the monitor's real path: :class:`~dat_runtime.runtime.monitor_service.Monitor`'s queue and
``take`` (``take_telemetry``, ``codec.decode``, ``TraceAssembler.add``, the journal append),
then what its loop does after each take (the receipts with their fsync, the refill check, the
progress report), on a clock that advances as a lockstep run of 25 steps/s would.  Only Zenoh is
left out: the samples are put on the queue directly, and the receipts and queries go to a
session that drops them.  Printed: the main thread's CPU time (``time.process_time``) per
agent·step of the ingest, and of writing the results directory after it.

Memory: a long replay (N = 1,000, 2,000 steps) prints the process's anonymous resident memory
(``RssAnon`` of ``/proc/self/status``) and its file pages (``RssFile``) at a quarter, half, three
quarters and the end of the ingest.

``--live`` runs ``dat-runtime run`` at N = 1,000, K = 250 over Zenoh (``bench_scale.run_case``)
and prints the monitor's CPU per step while the agents ran (every thread, its start included).
The load average is printed beside every figure: on a shared host the figures move with it.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for where in (ROOT, ROOT / "bench"):
    if str(where) not in sys.path:
        sys.path.insert(0, str(where))

import bench_scale  # noqa: E402

from dat_runtime import config  # noqa: E402
from dat_runtime.runtime import monitor_wire  # noqa: E402
from dat_runtime.runtime.monitor_service import Monitor  # noqa: E402
from dat_runtime.runtime.session import Network  # noqa: E402
from dat_runtime.transport import codec, keys  # noqa: E402

BATCH = 50
STEPS_PER_S = 25.0  # the clock of the replay: a lockstep run at this rate


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


@dataclass
class _Sample:
    """What the monitor reads of a ``zenoh.Sample``."""

    key_expr: str
    payload: _Payload
    timestamp: None = None


class _Session:
    """Takes the receipts and cache queries and drops them."""

    def __init__(self) -> None:
        self.puts = 0

    def put(self, *args: object, **kwargs: object) -> None:
        self.puts += 1

    def get(self, *args: object, **kwargs: object) -> None:
        pass


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.1f}/{five:.1f} (1/5 min) on {os.cpu_count()} cores"


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def window(cfg: config.Config, params, first: int, steps: int, rng) -> list[_Sample]:
    """Every agent's telemetry sample of the batch of steps ``first`` … ``first + B − 1``."""
    run = cfg.runtime.run
    run_id, n = codec.run_id(run), params.stages
    k = min(BATCH, steps - first)
    done = first + k  # steps collected so far: received + lost = degree · done
    out = []
    for i in range(params.n_agents):
        d = len(params.neighbours(i))
        received = (d * done * 3) // 4
        counters = [received, d * done - received, d * done - received, 0, 0]
        links = np.column_stack([np.full(d, done // 2), np.full(d, done // 4), np.zeros(d)])
        rows = rng.standard_normal((k, n + 2))
        values = np.concatenate([rows.ravel(), counters, links.ravel()])
        payload = codec.encode(codec.Kind.TELEMETRY, run_id, i, first, n, values)
        out.append(_Sample(keys.telemetry(run, i), _Payload(payload)))
    return out


@dataclass
class Replay:
    n_agents: int
    steps: int
    ingest_s: float  # main-thread CPU of the ingest
    write_s: float  # main-thread CPU of writing the results directory
    memory: list[tuple[float, int, int]]  # (fraction of the ingest, RssAnon kB, RssFile kB)
    complete: bool

    @property
    def us_per_agent_step(self) -> float:
        return 1e6 * self.ingest_s / (self.n_agents * self.steps)


def replay(n_agents: int, steps: int, *, write: bool = True, per_take: int = 250) -> Replay:
    """Replay ``steps`` steps of an ``n_agents`` run through a monitor (module docstring);
    ``per_take`` samples are queued before each ``take`` (what a wake of the loop finds)."""
    sets = bench_scale.geometric(n_agents)
    cfg = config.load(None, [*sets, f"run.steps={steps}"])
    params = config.resolve(cfg, allow_inadmissible=True)
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        mon = Monitor(cfg, params, Network(), Path(tmp) / "r")
        mon.out.mkdir(parents=True, exist_ok=True)
        mon.replay()  # opens the journal
        session = _Session()
        mon._inbox = queue.Queue()
        mon.acks = monitor_wire.Acks(session, mon.journal, mon.asm, mon.rt.run, mon.run_id)
        mon.refill = monitor_wire.Refill(session, mon.asm, mon.rt.run, mon._inbox.put)
        firsts = list(range(0, steps, BATCH))
        marks = {len(firsts) * q // 4: q / 4 for q in (1, 2, 3, 4)}
        memory = []
        now, last_report = 0.0, 0.0
        dt = BATCH / STEPS_PER_S * per_take / n_agents  # the clock: one window per BATCH steps
        ingest = 0.0
        for w, first in enumerate(firsts, 1):
            samples = window(cfg, params, first, steps, rng)  # not timed: the agents' part
            cpu0 = time.process_time()
            for at in range(0, len(samples), per_take):
                for s in samples[at : at + per_take]:
                    mon._inbox.put(s)
                mon.take()
                now += dt
                mon.acks.send(now)
                mon.refill.check(now)
                mon.hb.step(mon.asm.complete_upto() + 1)
                if now - last_report > 0.25:
                    mon._report()
                    last_report = now
            ingest += time.process_time() - cpu0
            del samples
            if w in marks:
                memory.append((marks.pop(w), _status_kb("RssAnon"), _status_kb("RssFile")))
        cpu0 = time.process_time()
        mon.acks.send(now + 10.0, force=True)
        ingest += time.process_time() - cpu0
        complete = mon.asm.done()
        write_s = float("nan")
        if write:
            cpu0 = time.process_time()
            mon.journal.close()
            mon.write()
            write_s = time.process_time() - cpu0
        else:
            mon.journal.close()
    return Replay(n_agents, steps, ingest, write_s, memory, complete)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--live", action="store_true", help="also a real N = 1,000 run over Zenoh")
    ap.add_argument("--long-steps", type=int, default=2000, help="steps of the memory run")
    args = ap.parse_args()
    print(f"start: {_load()}", flush=True)
    for n_agents in (32, 100, 1000):
        steps = max(300, 300_000 // n_agents // BATCH * BATCH)
        r = replay(n_agents, steps)
        print(
            f"replay N={n_agents:<5d} {steps:5d} steps: ingest {r.us_per_agent_step:5.2f} µs CPU "
            f"per agent·step ({1e3 * r.ingest_s / steps:6.2f} ms per step); writing the results "
            f"{1e3 * r.write_s:6.0f} ms; complete {r.complete}  [{_load()}]",
            flush=True,
        )
    r = replay(1000, args.long_steps, write=False)
    shown = ", ".join(f"{f:.2f}: {a / 1024:.0f} + {b / 1024:.0f} MB" for f, a, b in r.memory)
    print(
        f"memory, N=1000, {args.long_steps} steps ({r.us_per_agent_step:.2f} µs per agent·step): "
        f"RssAnon + RssFile at {shown}  [{_load()}]",
        flush=True,
    )
    if args.live:
        steps = 300
        lr = bench_scale.run_case(1000, 250, steps)
        cpu = lr.samples.monitor_cpu_running_s
        print(
            f"live N=1000 K=250 {steps} steps: {lr.steps_per_s:.1f} steps/s; the monitor "
            f"{1e3 * cpu / steps:.1f} ms CPU per step while the agents ran (every thread, its "
            f"start included: {1e6 * cpu / (steps * 1000):.1f} µs per agent·step)  [{_load()}]",
            flush=True,
        )


if __name__ == "__main__":
    main()
