"""Sweep benchmark: 24 points × 1,000 trials on the paper example, Dask LocalCluster vs a loop.

    python bench/bench_sweep.py [--trials 1000] [--steps 1000] [--workers 2] [--keep DIR]

1. The sweep: network.drop_prob = 0, 0.1, …, 0.7 × algorithm.tau = 0, 2, 5 (24 points), each
   ``--trials`` trials of ``--steps`` steps.  Timed three ways: a serial loop in this process
   (``sweep.run_trials`` per point, the compiled engine on all its threads), the sweep on a
   LocalCluster of ``--workers`` single-threaded processes (``sweep.run``: planning, tasks,
   writing the points), and the LocalCluster's start and stop on their own.  The figures of both
   must be identical; the script says so.
2. The per-point overhead: one small point (10 trials × 100 steps) run directly, submitted to
   the warm cluster as one task, and run as a one-point ``sweep.run`` (planning, the task, the
   point's directory and sweep.parquet), each ``--repeat`` times; medians.

It prints figures and asserts nothing about speed.  ``--keep DIR`` keeps the Dask sweep's
directory (``dat-runtime plot DIR`` draws its figure).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dat_runtime import results
from dat_runtime import sweeps as sweep
from dat_runtime.core import theory

GRID = {
    "network.drop_prob": [round(0.1 * i, 1) for i in range(8)],
    "algorithm.tau": [0, 2, 5],
}


def _serial(sp: sweep.SweepPlan) -> tuple[float, dict[str, dict]]:
    finals = {}
    t0 = time.perf_counter()
    for p in sp.points:
        c = p.config
        x, r = sweep.run_trials(p.params, c.run.steps, c.run.seed, c.simulate.mode.value,
                                "numba", 0, p.trials)  # fmt: skip
        final = results.final_figures(p.params, theory.analyse(p.params), x, r, c.run.steps - 1)
        finals[p.key] = asdict(final)
    return time.perf_counter() - t0, finals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()

    sp = sweep.plan(None, GRID, trials=args.trials, steps=args.steps)
    n = len(sp.points)
    print(f"sweep: {n} points × {args.trials} trials × {args.steps} steps (paper example)")
    # warm the compiled engine in this process (its first call loads the cache)
    p0 = sp.points[0]
    sweep.run_trials(p0.params, 10, 0, "full", "numba", 0, 2)
    serial_s, serial_finals = _serial(sp)
    print(f"  serial loop in this process:      {serial_s:8.2f} s  ({serial_s / n:.3f} s/point)")

    work = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    try:
        t0 = time.perf_counter()
        cluster = sweep._Cluster(None, args.workers, 5.0)
        start_s = time.perf_counter() - t0
        try:
            client = cluster.client
            # warm every worker (the first call in a process loads the compiled engine)
            warm = [client.submit(sweep.run_trials, p0.params, 10, 0, "full", "numba", 0, 2,
                                  pure=False, workers=[w]) for w in client.scheduler_info()
                    ["workers"]]  # fmt: skip
            client.gather(warm)
            out = work / "sweep"
            t0 = time.perf_counter()
            outcome = sweep.run(None, GRID, trials=args.trials, steps=args.steps,
                                scheduler=client, out=out)  # fmt: skip
            dask_s = time.perf_counter() - t0
            table = outcome.table
            same = all(
                all(row[k] == serial_finals[row["point"]][k] for k in
                    ("error_of_mean", "error_of_mean_se", "mean_error_norm", "delta"))
                for _, row in table.iterrows()
            )  # fmt: skip
            print(f"  Dask LocalCluster, {args.workers} workers:     {dask_s:8.2f} s  "
                  f"({dask_s / n:.3f} s/point; the cluster's start: {start_s:.2f} s)")  # fmt: skip
            print(f"  ratio serial / Dask:              {serial_s / dask_s:8.2f}x  "
                  f"(with the cluster's start: {serial_s / (dask_s + start_s):.2f}x)")  # fmt: skip
            print(f"  identical figures: {same}")

            # the per-point overhead
            small = sweep.plan(None, {"network.drop_prob": [0.5]}, trials=10, steps=100)
            ps = small.points[0]
            direct, task, whole = [], [], []
            for i in range(args.repeat):
                t0 = time.perf_counter()
                sweep.run_trials(ps.params, 100, 0, "full", "numba", 0, 10)
                direct.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                client.submit(sweep.run_trials, ps.params, 100, 0, "full", "numba", 0, 10,
                              pure=False).result()  # fmt: skip
                task.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                sweep.run(None, {"network.drop_prob": [0.5]}, trials=10, steps=100,
                          scheduler=client, out=work / f"one-{i}")  # fmt: skip
                whole.append(time.perf_counter() - t0)
            d, t, w = (statistics.median(v) * 1e3 for v in (direct, task, whole))
            print(f"one point of 10 trials × 100 steps (median of {args.repeat}):")
            print(f"  simulate directly:                {d:8.1f} ms")
            print(f"  one Dask task (submit + result):  {t:8.1f} ms  (overhead {t - d:.1f} ms)")
            print(f"  a one-point sweep.run:            {w:8.1f} ms  (overhead {w - d:.1f} ms)")
        finally:
            t0 = time.perf_counter()
            cluster.close()
            print(f"the cluster's stop: {time.perf_counter() - t0:.2f} s")
        if args.keep is not None:
            shutil.rmtree(args.keep, ignore_errors=True)
            shutil.copytree(work / "sweep", args.keep)
            print(f"kept the sweep in {args.keep}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"load average at the end: {np.round(__import__('os').getloadavg(), 2).tolist()}")


if __name__ == "__main__":
    main()
