"""Step rate of ``dat-runtime run`` (lockstep, one host) against the bare exchange, same run.

    python bench/bench_run.py           # N = 4 with n = 10 and n = 100, N = 16 with n = 10
    python bench/bench_run.py --quick   # fewer steps
    python bench/bench_run.py --journal # the agents' journals on against off, same cases

For each case the bare lockstep exchange (bench/bench_exchange.py: the same number of processes
on the same path graph, the same payload size, no algorithm) is measured first, then a real
``dat-runtime run`` of the paper's algorithm on a path graph of N agents.  Each agent reports its
steady step rate (after a warm-up), its main thread's CPU time per step and its memory when it
ends; the run's rate is the slowest agent's, as in the bare exchange.  Each case is measured in
``--repeat`` interleaved rounds (default 5) and the medians are printed, with their range: on a
small machine one lockstep rate varies by ±25% from run to run.  Printed for the two Kalman
filters an agent can run (numpy, the default, and filterpy, which loads SciPy): the rate, its
ratio to the bare exchange (target ≥ 0.6), the CPU time per step and the memory per agent
process (target ≤ 60 MB resident).  Under the table, each case's ratios round by round (each
run over the bare exchange of its own round, measured just before it) and their median: a slow
or fast spell of the machine moves both rates of a round, so these spread less than the rates.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.bench_exchange import bare_exchange  # noqa: E402

_AGENT = re.compile(
    r"agent (\d+): (\d+) steps at ([\d.]+) steps/s \((\d+) µs CPU per step in the main thread, "
    r"\S+ over all threads\), "
    r"RSS ([\d.]+) MB, USS ([\d.]+) MB"
)


def run_rate(
    n_agents: int, stages: int, steps: int, kalman: str, sets: tuple[str, ...] = ()
) -> tuple[float, float, float, float]:
    """(slowest agent's steps/s, mean main-thread µs CPU per step, mean RSS MB, mean USS MB per
    agent) of one ``dat-runtime run``."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "dat_runtime",
            "run",
            "--steps",
            str(steps),
            "--stages",
            str(stages),
            "--out",
            str(Path(tmp) / "r"),
            "--set",
            f"graph={{kind='path', agents={n_agents}}}",
            "--set",
            "reference.input={kind='zero'}",
            "--set",
            "reference.initial=1.0",
            "--set",
            f"runtime.kalman='{kalman}'",
            *(arg for kv in sets for arg in ("--set", kv)),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if res.returncode != 0:
            raise RuntimeError(res.stderr)
    rows = [m.groups() for m in _AGENT.finditer(res.stderr)]
    if len(rows) != n_agents:
        raise RuntimeError(f"expected {n_agents} agent reports:\n{res.stderr}")
    return (
        min(float(r[2]) for r in rows),
        statistics.mean(float(r[3]) for r in rows),
        statistics.mean(float(r[4]) for r in rows),
        statistics.mean(float(r[5]) for r in rows),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a fifth of the steps, one repeat")
    ap.add_argument(
        "--repeat", type=int, default=5, help="rounds of bare, numpy and filterpy per case"
    )
    ap.add_argument(
        "--journal",
        action="store_true",
        help="instead: each case with the agents' journals on (the default) and off, side by side",
    )
    args = ap.parse_args()
    repeat = 1 if args.quick else max(1, args.repeat)
    if args.journal:
        journal_cost(repeat, args.quick)
        return
    cases = [(4, 10, 3000), (4, 100, 3000), (16, 10, 1000)]
    print(
        f"{repeat} interleaved rounds per case (bare, run with each filter), medians: steps/s of "
        "the slowest agent (the ratio of the medians to the bare exchange's), main-thread CPU µs "
        "per step, memory per agent process (RSS/USS MB; USS = not shared)"
    )
    print(f"{'case':<13}{'bare':>14} | {'run, numpy KF (default)':>36} | {'run, filterpy KF':>36}")
    med = statistics.median
    for n_agents, stages, steps in cases:
        if args.quick:
            steps //= 5
        bare, runs = [], {"numpy": [], "filterpy": []}
        for _ in range(repeat):  # interleaved: a slow spell of the machine hits all three
            bare.append(bare_exchange(k=n_agents, n=stages, steps=steps))
            for kalman, out in runs.items():
                out.append(run_rate(n_agents, stages, steps, kalman))
        bare_rate = med(b.steps_per_s for b in bare)
        bare_cpu = med(statistics.mean(b.cpu_us_per_step) for b in bare)
        cells = []
        for rows in runs.values():
            rate, cpu, rss, uss = (med(r[i] for r in rows) for i in range(4))
            ratio = rate / bare_rate
            cells.append(f"{rate:5.0f} ({ratio:4.2f}×) {cpu:4.0f} µs {rss:5.1f}/{uss:4.1f} MB")
        print(
            f"N={n_agents:<3d} n={stages:<4d}{bare_rate:>6.0f} {bare_cpu:4.0f} µs | "
            f"{cells[0]:>36} | {cells[1]:>36}",
            flush=True,
        )
        if repeat > 1:
            ranges = {"bare": [b.steps_per_s for b in bare]}
            ranges |= {k: [r[0] for r in v] for k, v in runs.items()}
            spread = [f"{k} {min(v):.0f}–{max(v):.0f}" for k, v in ranges.items()]
            print(f"{'':13}range: " + ", ".join(spread), flush=True)
            for kalman, rows in runs.items():
                paired = [r[0] / b.steps_per_s for r, b in zip(rows, bare, strict=True)]
                listed = " ".join(f"{x:.2f}" for x in paired)
                print(f"{'':13}{kalman} by round: {listed} (median {med(paired):.2f}×)", flush=True)


def journal_write_us(stages: int, degree: int = 2, steps: int = 20_000) -> float:
    """CPU µs (this thread) of one step's journal record as an agent writes it: the counters
    snapshot, the one-step payload filled in place (Recorder.last_into) and the framed write(2)."""
    import time

    from dat_runtime.runtime.agent_journal import AgentJournal
    from dat_runtime.runtime.telemetry import Recorder
    from dat_runtime.transport.base import LinkCounters

    counters = {j: LinkCounters(received=1) for j in range(degree)}
    order = sorted(counters)
    batch = Recorder(stages, steps)
    x = np.zeros(stages)
    with tempfile.TemporaryDirectory() as tmp:
        journal = AgentJournal(
            Path(tmp), run="bench", agent=0, steps=steps, seed=0, stages=stages, rejoin=False
        )
        journal.begin(0)
        record = journal.writer(stages + 2 + 5 + 3 * degree)
        spent = 0.0
        for m in range(steps):
            batch.add(x, 1.0, 1.0)
            t0 = time.thread_time()
            c = {j: v.copy() for j, v in counters.items()}  # what transport.counters() returns
            batch.last_into(record.values, c, [m] * degree, order)
            record.write(m)
            spent += time.thread_time() - t0
        journal.close()
    return 1e6 * spent / steps


def journal_cost(repeat: int, quick: bool) -> None:
    """The agents' journal (runtime.journal_dir, on under ``run``) against none, in interleaved
    rounds: the slowest agent's steps/s and the agents' main-thread CPU µs per step, medians, and
    the CPU the journal adds per step (on − off, paired by round); then the journal's own write,
    timed alone in this process (a figure a loaded machine moves less)."""
    med = statistics.median
    for stages in (10, 100):
        print(f"one step's journal record, n = {stages}: {journal_write_us(stages):.1f} µs CPU")
    off = ("runtime.journal_dir=''",)
    print(f"{repeat} interleaved rounds per case (journal off, on), medians")
    print(f"{'case':<13}{'off: steps/s, µs/step':>24}{'on: steps/s, µs/step':>24}  journal adds")
    for n_agents, stages, steps in [(4, 10, 3000), (4, 100, 3000)]:
        if quick:
            steps //= 5
        rows: dict[str, list[tuple[float, float, float, float]]] = {"off": [], "on": []}
        for _ in range(repeat):
            rows["off"].append(run_rate(n_agents, stages, steps, "numpy", off))
            rows["on"].append(run_rate(n_agents, stages, steps, "numpy"))
        cells = [
            f"{med(r[0] for r in v):6.0f} {med(r[1] for r in v):6.0f} µs" for v in rows.values()
        ]
        extra = [b[1] - a[1] for a, b in zip(rows["off"], rows["on"], strict=True)]
        ratio = [b[0] / a[0] for a, b in zip(rows["off"], rows["on"], strict=True)]
        print(
            f"N={n_agents:<3d} n={stages:<4d}{cells[0]:>24}{cells[1]:>24}  "
            f"{med(extra):+.1f} µs CPU per step (rounds {' '.join(f'{x:+.0f}' for x in extra)}), "
            f"rate ×{med(ratio):.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
