"""Simulator throughput in agent·stage·steps per second, and vectorised vs per-agent core.

    python bench/bench_sim.py            # the figures in docs/benchmarks.md
    python bench/bench_sim.py --quick    # a smaller run to check the script works

(a) the paper example with n = 100, M = 1000 trials, T = 1000 steps;
(b) a random geometric graph of N = 10,000 agents (configs/geometric_10k.toml), n = 10, T = 1000,
    M = 1;
(c) the same case run by the per-agent core (filterpy, one AgentCore per agent) and by the simulator
    in the same process, and their ratio.

(a) and (b) run both engines, compiled (numba, the default) and numpy, side by side; each figure is
the best of a few runs after a warm-up run (which compiles, or loads the compiled cache).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numba

from dat_runtime import config
from dat_runtime.core.network import run_network
from dat_runtime.sim import simulate

ROOT = Path(__file__).resolve().parents[1]


def rate(params, trials: int, steps: int, engine: str, repeat: int) -> tuple[float, float]:
    """(best agent·stage·steps per second, seconds of the best run) over ``repeat`` runs."""
    simulate(params, trials=trials, steps=2, seed=0, record=False, engine=engine)  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulate(params, trials=trials, steps=steps, seed=0, record=False, engine=engine)
        best = min(best, time.perf_counter() - t0)
    return params.n_agents * params.stages * trials * steps / best, best


def both(label: str, params, trials: int, steps: int, repeat: int) -> float:
    """Print both engines' rates for one case; return the compiled engine's."""
    r_nb, t_nb = rate(params, trials, steps, "numba", repeat)
    r_np, t_np = rate(params, trials, steps, "numpy", repeat)
    print(
        f"{label}: numba {r_nb:.3g} agent·stage·steps/s ({t_nb:.2f} s), "
        f"numpy {r_np:.3g} ({t_np:.2f} s); numba/numpy {r_nb / r_np:.2f}×"
    )
    return r_nb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke test)")
    args = ap.parse_args()
    scale = 10 if args.quick else 1
    repeat = 1 if args.quick else 3
    print(f"numba {numba.__version__}, {numba.get_num_threads()} threads")

    paper = config.resolve(config.load(None, ["algorithm.stages=100"]))
    m, t = 1000 // scale, 1000 // scale
    both(f"(a) paper example, n=100, M={m}, T={t}", paper, m, t, repeat)

    t0 = time.perf_counter()
    geo = config.resolve(config.load(ROOT / "configs" / "geometric_10k.toml"))
    t_build = time.perf_counter() - t0
    r_b = both(
        f"(b) geometric graph, N={geo.n_agents}, |E|={len(geo.edges)}, n=10, T={1000 // scale} "
        f"(graph built in {t_build:.2f} s)",
        geo,
        1,
        1000 // scale,
        repeat,
    )
    print(f"    target for (b) 1e8: {'met' if r_b >= 1e8 else 'NOT met'} ({r_b / 1e8:.2f}×)")

    common = config.resolve(config.load(None))  # paper example, n = 10
    steps = 300 // scale
    t0 = time.perf_counter()
    run_network(common, steps, seed=0)
    t_core = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate(common, trials=1, steps=steps, seed=0, record=True)
    t_sim1 = time.perf_counter() - t0
    m = 100
    t0 = time.perf_counter()
    simulate(common, trials=m, steps=steps, seed=0, record=True)
    t_sim_m = time.perf_counter() - t0
    print(
        f"(c) paper example n=10, T={steps}: per-agent core {t_core:.3f} s/trial, "
        f"simulator {t_sim1:.3f} s for 1 trial ({t_core / t_sim1:.1f}×), "
        f"{t_sim_m / m:.4f} s/trial over M={m} ({t_core / (t_sim_m / m):.0f}×)"
    )


if __name__ == "__main__":
    main()
