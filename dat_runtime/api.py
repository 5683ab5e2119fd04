"""The Python API: what the commands do, as functions returning Python and pandas objects.

The names are exported from the package (``from dat_runtime import simulate``) and are the stable
interface; docs/python-api.md documents them with a runnable example.

- :func:`load_config`: a TOML file (or the embedded paper example) with ``dotted.key=value``
  overrides, validated.
- :func:`theory`: the expected graph, the admissible gains, Theorem 1's bound and Lemma 4's value.
- :func:`simulate`: a Monte Carlo simulation, optionally written as a results directory.
- :func:`sweep`: a grid of simulations on Dask (:mod:`dat_runtime.sweeps`), as a DataFrame.
- :func:`read_summary`, :func:`read_trace`, :func:`read_sweep`: results directories into Python.

A sweep on the default ``LocalCluster`` starts worker processes by spawning fresh interpreters,
which import the caller's main module again: a script that calls :func:`sweep` must do so under
``if __name__ == "__main__":`` (a notebook needs nothing).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime import config as cfg_mod
from dat_runtime import results
from dat_runtime.core import theory as th_mod
from dat_runtime.core.params import Mode, Params

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "Simulation",
    "TheoryReport",
    "load_config",
    "read_summary",
    "read_sweep",
    "read_trace",
    "simulate",
    "sweep",
    "theory",
]

ConfigLike = cfg_mod.Config | str | Path | None


def load_config(path: str | Path | None = None, sets: Sequence[str] = ()) -> cfg_mod.Config:
    """The config in ``path`` (TOML; None: the embedded paper example) with ``sets``
    (``"network.drop_prob=0.2"``, values in TOML) applied and validated (ConfigError)."""
    return cfg_mod.load(path, list(sets))


def _config(source: ConfigLike, sets: Sequence[str]) -> cfg_mod.Config:
    if isinstance(source, cfg_mod.Config):
        if not sets:
            return source
        data = source.model_dump(mode="json", exclude_none=True)
        return cfg_mod.from_dict(cfg_mod.apply_overrides(data, list(sets)))
    return load_config(source, sets)


@dataclass(frozen=True)
class TheoryReport:
    """What the theory says of a config: the expected graph's numbers and, per stage count n in
    ``stages``, Theorem 1's bound (α/β)^n ‖r̃*‖ and Lemma 4's ‖r̄* 1 − x^{n,*}‖."""

    theory: th_mod.Theory
    admissible: bool
    violations: list[str]
    stages: list[int]
    bound: list[float]
    lemma4_error: list[float]

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self.theory), "admissible": self.admissible,
                "violations": self.violations, "stages": self.stages, "bound": self.bound,
                "lemma4_error": self.lemma4_error}  # fmt: skip


def theory(
    source: ConfigLike = None, *, sets: Sequence[str] = (), stages: Sequence[int] | None = None
) -> TheoryReport:
    """The theory of a config (inadmissible gains are reported, not refused)."""
    cfg = _config(source, sets)
    params = cfg_mod.resolve(cfg, allow_inadmissible=True)
    th = th_mod.analyse(params)
    ns = sorted(set(stages or [params.stages]))
    if ns[0] < 1:
        raise cfg_mod.ConfigError("stages: stage counts must be >= 1")
    x_all = th_mod.lemma4(params, max(ns))
    r_star = params.r_star
    violations = th_mod.admissibility_violations(params)
    return TheoryReport(
        theory=th,
        admissible=not violations,
        violations=violations,
        stages=ns,
        bound=[th_mod.bound(th, r_star, n) for n in ns],
        lemma4_error=[float(np.linalg.norm(x_all[n - 1] - r_star.mean())) for n in ns],
    )


@dataclass(frozen=True)
class Simulation:
    """A finished simulation: its figures at the last step and its records (T, M, N)."""

    config: cfg_mod.Config
    params: Params
    theory: th_mod.Theory
    final: results.Final
    x: NDArray[np.float64]  # x_i^n(k), (T, M, N)
    r: NDArray[np.float64]  # r_i(k)
    r_hat: NDArray[np.float64]  # the reference estimate used at step k
    out: Path | None  # the results directory, if one was written

    def trace(self) -> pd.DataFrame:
        """The records in trace.parquet's long format: one row per (trial, step, agent)."""
        import pandas as pd

        steps, trials, agents = self.x.shape
        idx = np.indices((trials, steps, agents)).reshape(3, -1)

        def long(a: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.ascontiguousarray(a.transpose(1, 0, 2)).ravel()

        return pd.DataFrame({"trial": idx[0], "step": idx[1], "agent": idx[2],
                             "x": long(self.x), "r": long(self.r),
                             "r_hat": long(self.r_hat)})  # fmt: skip


def simulate(
    source: ConfigLike = None,
    *,
    sets: Sequence[str] = (),
    trials: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    mode: str | None = None,
    engine: str | None = None,
    out: str | Path | None = None,
    overwrite: bool = False,
    allow_inadmissible: bool = False,
) -> Simulation:
    """``dat-runtime simulate`` without a subprocess: the same figures, and with ``out`` the same
    results directory (summary.json, trace.parquet)."""
    extra = {"simulate.trials": trials, "run.steps": steps, "run.seed": seed,
             "simulate.mode": None if mode is None else f'"{mode}"',
             "simulate.engine": None if engine is None else f'"{engine}"'}  # fmt: skip
    cfg = _config(source, [*sets, *(f"{k}={v}" for k, v in extra.items() if v is not None)])
    params = cfg_mod.resolve(cfg, allow_inadmissible=allow_inadmissible)
    out_dir = None if out is None else Path(out)
    if out_dir is not None:
        results.prepare_dir(out_dir, overwrite)
    from dat_runtime.sim import simulate as run_sim

    m, t, s = cfg.simulate.trials, cfg.run.steps, cfg.run.seed
    sim_mode = Mode(cfg.simulate.mode)
    res = run_sim(params, trials=m, steps=t, seed=s, mode=sim_mode, engine=cfg.simulate.engine)
    th = th_mod.analyse(params)
    assert res.x is not None and res.r is not None and res.r_hat is not None
    final = results.final_figures(params, th, res.x[-1], res.r[-1], t - 1)
    if out_dir is not None:
        results.write(out_dir, config=cfg.model_dump(mode="json"), params=params, th=th,
                      final=final, source={"source": "simulate", "mode": sim_mode.value,
                                           "trials": m, "steps": t, "seed": s},
                      x=res.x, r=res.r, r_hat=res.r_hat)  # fmt: skip
    return Simulation(cfg, params, th, final, res.x, res.r, res.r_hat, out_dir)


def sweep(
    source: ConfigLike | Mapping[str, Any] = None,
    grid: Mapping[str, Sequence[Any]] | Sequence[str] = (),
    *,
    out: str | Path,
    sets: Sequence[str] = (),
    trials: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    scheduler: Any = None,
    workers: int | None = None,
    trials_per_task: int | None = None,
    allow_inadmissible: bool = False,
    progress: bool = False,
) -> pd.DataFrame:
    """``dat-runtime sweep``: every point of ``grid`` ({key: [values]} or ``"KEY=V1,V2"``
    strings) simulated on Dask and written to ``out``; returns sweep.parquet's table.

    ``scheduler``: None (a LocalCluster of ``workers`` processes on this machine), an address
    (``"tcp://HOST:8786"``) or a ``distributed.Client``.  Points already in ``out`` are not run
    again (see :mod:`dat_runtime.sweeps`).
    """
    from dat_runtime import sweeps as sweep_mod

    outcome = sweep_mod.run(
        source, grid, out=out, sets=sets, trials=trials, steps=steps, seed=seed,
        scheduler=scheduler, workers=workers, trials_per_task=trials_per_task,
        allow_inadmissible=allow_inadmissible, progress=progress,
    )  # fmt: skip
    return outcome.table


def read_summary(out: str | Path) -> dict[str, Any]:
    """A results directory's summary.json (from simulate, run or a sweep's point)."""
    path = Path(out) / "summary.json"
    if not path.exists():
        raise cfg_mod.ConfigError(f"{out}: no summary.json (not a results directory)")
    return results.read_summary(Path(out))


def read_trace(out: str | Path) -> pd.DataFrame:
    """A results directory's trace.parquet as a pandas DataFrame."""
    path = Path(out) / "trace.parquet"
    if not path.exists():
        raise cfg_mod.ConfigError(f"{out}: no trace.parquet (not a results directory)")
    return results.read_trace(Path(out)).to_pandas()


def read_sweep(out: str | Path) -> pd.DataFrame:
    """A sweep directory's sweep.parquet as a pandas DataFrame."""
    from dat_runtime import sweeps as sweep_mod

    return sweep_mod.read(out)
