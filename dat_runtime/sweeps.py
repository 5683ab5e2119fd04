"""Parameter sweeps: every point of a Cartesian grid of config values is one ``simulate``, on Dask.

A sweep is planned in full before anything runs: every ``KEY=V1,V2,…`` of the grid is checked
against the config schema (an unknown key, a value that does not parse or does not validate, an
empty grid are refused with one line), every point is resolved, and the scheduler is reached
(within ``connect_timeout_s``).  Then the points run on Dask distributed: a ``LocalCluster`` on
this machine by default, or the scheduler at ``scheduler`` (``tcp://HOST:8786``).

Rules the results rely on:

- **A point is its resolved config.**  Its key is the SHA-256 of the fully resolved config
  (every section, the trials, steps, seed, mode and engine), so a point whose
  ``points/<key>/summary.json`` exists is not run again: an interrupted sweep resumes.
- **Trials may be split over tasks.**  Each task runs trials ``first … first + count − 1`` of a
  point (``sim.simulate(first_trial=…)``); the draws are counter-based and every trial's rows are
  computed on their own, so the assembled (trial, agent) samples, and every figure made of them,
  are the same bits whatever the split and the same as one ``simulate`` of the point.
- **A task returns the last recorded step only**: x^n and r at step T − 1, what the final figures
  of ``summary.json`` are made of (:func:`dat_runtime.results.final_figures`).  A point's
  directory holds that summary; no trace (M trials × T steps per point would not fit a sweep).
- **Inadmissible gains are refused per point**, with the reason (the first violation of Lemma 4's
  ranges), unless ``allow_inadmissible``; the sweep goes on with the others.
- **Every finished point is kept.**  A point's directory is written (under a temporary name,
  then renamed) as soon as its last task is in, and ``sweep.parquet`` is rewritten after each
  point, its unfinished points marked ``pending``.  Ctrl-C stops the sweep between points.

``sweep.parquet`` has one row per point in grid order: one column per grid key (a value that is
a list or a table is stored as its JSON text), ``point`` (the key), ``status`` (``done``,
``refused``, ``pending``), ``admissible`` and ``reason``, ``trials``, ``steps``, ``seed``, the
final figures with their Monte Carlo standard errors, and the theory: ``bound`` (Theorem 1),
``lemma4_error``, ``ratio`` (α/β), ``rate`` and ``lambda2``.  The theory is the paper's, for
Bernoulli drops θ alone: ``theory_applies`` is False for a point with a latency or bursts, which
it does not cover (docs/beyond-the-paper.md).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime import config as cfg_mod
from dat_runtime import results
from dat_runtime.core import theory
from dat_runtime.core.params import Mode, Params
from dat_runtime.errors import ConfigError, DatError

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "Point",
    "SweepOutcome",
    "SweepPlan",
    "parse_grid",
    "plan",
    "read",
    "run",
    "run_trials",
    "split_values",
]

SWEEP_FILE = "sweep.parquet"
POINTS_DIR = "points"
KEY_VERSION = 1  # part of every point's key: a change of what a point computes changes it
FINAL_FIELDS = [f.name for f in fields(results.Final)]


# ------------------------------------------------------------------------------- the grid
def split_values(text: str) -> list[str]:
    """Split ``V1,V2,…`` at the commas outside brackets, braces and quotes (a value is TOML, so
    ``[0.1, 0.2],[0.3, 0.4]`` is two lists)."""
    parts, depth, quote, start = [], 0, "", 0
    for i, c in enumerate(text):
        if quote:
            if c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid(items: Sequence[str]) -> dict[str, list[Any]]:
    """``["KEY=V1,V2", …]`` (the ``--grid`` options) as {key: [values]}; values are TOML (a
    bare word is a string).  The values are checked against the schema by :func:`plan`."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, rest = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--grid {item!r}: expected KEY=V1,V2,…")
        if key in grid:
            raise ConfigError(f"--grid {key}: given twice")
        texts = split_values(rest)
        if rest.strip() == "" or any(t == "" for t in texts):
            raise ConfigError(f"--grid {key}: expected comma-separated values, got {rest!r}")
        try:
            grid[key] = [cfg_mod.parse_value(t) for t in texts]
        except ConfigError as err:
            raise ConfigError(f"--grid {key}: {err}") from None
    return grid


# ------------------------------------------------------------------------------- the points
@dataclass(frozen=True)
class Point:
    """One point of the grid: its values, its resolved config and what the theory says of it."""

    index: int
    values: dict[str, Any]  # grid key -> value
    config: cfg_mod.Config
    key: str  # SHA-256 of the resolved config (hex, 16 characters shown in paths)
    params: Params
    admissible: bool
    reason: str | None  # why the point is refused (None: it runs)
    theory: dict[str, float]  # bound, lemma4_error, ratio, rate, lambda2

    @property
    def refused(self) -> bool:
        return self.reason is not None

    @property
    def trials(self) -> int:
        return self.config.simulate.trials


@dataclass(frozen=True)
class SweepPlan:
    grid: dict[str, list[Any]]
    points: list[Point]
    steps: int
    seed: int


def _engine(name: str) -> str:
    from dat_runtime.sim import numba_available

    if name == "auto":
        return "numba" if numba_available() else "numpy"
    return name


def point_key(cfg: cfg_mod.Config) -> str:
    """The key of a resolved config: SHA-256 of its canonical JSON (engine resolved)."""
    data = cfg.model_dump(mode="json")
    data["simulate"]["engine"] = _engine(cfg.simulate.engine)
    blob = json.dumps({"key_version": KEY_VERSION, "config": data}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _theory_of(params: Params) -> dict[str, float]:
    th = theory.analyse(params)
    r_star = params.r_star
    x_star = theory.lemma4(params)[-1]
    return {
        "bound": theory.bound(th, r_star, params.stages),
        "lemma4_error": float(np.linalg.norm(r_star.mean() - x_star)),
        "ratio": th.ratio,
        "rate": th.rate,
        "lambda2": th.lambda2,
    }


def _base_dict(source: str | Path | cfg_mod.Config | Mapping[str, Any] | None) -> dict[str, Any]:
    if source is None:
        return cfg_mod.default_dict()
    if isinstance(source, cfg_mod.Config):
        return source.model_dump(mode="json", exclude_none=True)
    if isinstance(source, Mapping):
        return dict(source)
    return cfg_mod.read_toml(source)


def plan(
    source: str | Path | cfg_mod.Config | Mapping[str, Any] | None,
    grid: Mapping[str, Sequence[Any]],
    *,
    sets: Sequence[str] = (),
    trials: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    allow_inadmissible: bool = False,
) -> SweepPlan:
    """Every point of ``grid`` over the config ``source`` (a TOML path, a Config, a raw dict, or
    None for the paper example) with ``sets`` overrides; refuses bad input (ConfigError)."""
    if not grid or any(len(v) == 0 for v in grid.values()):
        raise ConfigError("--grid: the grid is empty (give at least one KEY=V1,V2,…)")
    fixed = [f"{k}={v}" for k, v in
             (("simulate.trials", trials), ("run.steps", steps), ("run.seed", seed))
             if v is not None]  # fmt: skip
    base = cfg_mod.apply_overrides(_base_dict(source), [*sets, *fixed])
    cfg_mod.from_dict(base)  # the config itself is valid before any grid value is tried
    for key, values in grid.items():  # each value on its own, so the error names it
        for value in values:
            data = cfg_mod.apply_overrides(base, [])
            cfg_mod.set_dotted(data, key, value, option="--grid")
            try:
                cfg_mod.from_dict(data)
            except ConfigError as err:
                if str(err).endswith("unknown key"):
                    raise ConfigError(f"--grid {key}: no such config key") from None
                raise ConfigError(f"--grid {key}={_show(value)}: {err}") from None
    keys = list(grid)
    points: list[Point] = []
    seen: dict[str, int] = {}
    for index, combo in enumerate(itertools.product(*(grid[k] for k in keys))):
        values = dict(zip(keys, combo, strict=True))
        data = cfg_mod.apply_overrides(base, [])
        for k, v in values.items():
            cfg_mod.set_dotted(data, k, v, option="--grid")
        where = ", ".join(f"{k}={_show(v)}" for k, v in values.items())
        try:
            cfg = cfg_mod.from_dict(data)
            params = cfg_mod.resolve(cfg, allow_inadmissible=True)
        except ConfigError as err:
            raise ConfigError(f"grid point {where}: {err}") from None
        key = point_key(cfg)
        if key in seen:
            raise ConfigError(f"grid point {where}: the same config as point {seen[key]}")
        seen[key] = index
        problems = theory.admissibility_violations(params)
        allowed = allow_inadmissible or cfg.algorithm.allow_inadmissible
        points.append(
            Point(
                index=index,
                values=values,
                config=cfg,
                key=key,
                params=params,
                admissible=not problems,
                reason=problems[0] if problems and not allowed else None,
                theory=_theory_of(params),
            )
        )
    first = points[0].config
    return SweepPlan(dict(grid), points, first.run.steps, first.run.seed)


def _show(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


# ------------------------------------------------------------------------------- the tasks
def run_trials(
    params: Params, steps: int, seed: int, mode: str, engine: str, first: int, count: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Trials ``first … first + count − 1`` of a point: (x^n, r) at step T − 1, each (count, N).

    The state at step T − 1 is the state after T − 1 steps, so T − 1 steps are run unrecorded.
    """
    from dat_runtime.sim import simulate

    res = simulate(
        params,
        trials=count,
        steps=steps - 1,
        seed=seed,
        mode=Mode(mode),
        record=False,
        engine=engine,  # type: ignore[arg-type]
        first_trial=first,
    )
    return np.ascontiguousarray(res.final_x[:, :, -1]), res.final_r


def _chunks(trials: int, per_task: int) -> list[tuple[int, int]]:
    return [(a, min(per_task, trials - a)) for a in range(0, trials, per_task)]


def _per_task(points: list[Point], workers: int, per_task: int | None) -> dict[str, int]:
    """Trials per task of each point: ``per_task`` if given; else a point is one task when there
    are at least twice as many points to run as workers, and split evenly so that there are
    about that many tasks otherwise."""
    if per_task is not None:
        if per_task < 1:
            raise ConfigError(f"--trials-per-task must be >= 1, got {per_task}")
        return {p.key: per_task for p in points}
    want = 2 * max(workers, 1)
    split = 1 if len(points) >= want else math.ceil(want / max(len(points), 1))
    return {p.key: max(1, math.ceil(p.trials / split)) for p in points}


# ------------------------------------------------------------------------------- results
def _point_dir(out: Path, p: Point) -> Path:
    return out / POINTS_DIR / p.key


def _read_final(out: Path, p: Point) -> dict[str, Any] | None:
    path = _point_dir(out, p) / "summary.json"
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a damaged point is run again
    return {k: (math.nan if v is None else v) for k, v in summary["final"].items()}


def _write_point(out: Path, p: Point, final: results.Final) -> None:
    target = _point_dir(out, p)
    tmp = target.with_name(f".{p.key}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    results.write_summary(
        tmp,
        config=p.config.model_dump(mode="json"),
        params=p.params,
        th=theory.analyse(p.params),
        final=final,
        source={
            "source": "sweep",
            "mode": p.config.simulate.mode.value,
            "trials": p.trials,
            "steps": p.config.run.steps,
            "seed": p.config.run.seed,
            "point": p.key,
            "grid_values": p.values,
        },
    )
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)


def _column_value(value: Any) -> Any:
    return json.dumps(value) if isinstance(value, (list, dict)) else value


def _table(sp: SweepPlan, finals: Mapping[str, Mapping[str, Any]]) -> pd.DataFrame:
    import pandas as pd

    rows = []
    for p in sp.points:
        row: dict[str, Any] = {k: _column_value(v) for k, v in p.values.items()}
        final = finals.get(p.key)
        status = "refused" if p.refused else ("done" if final is not None else "pending")
        row.update(
            point=p.key,
            status=status,
            admissible=p.admissible,
            reason=p.reason,
            trials=p.trials,
            steps=p.config.run.steps,
            seed=p.config.run.seed,
        )
        for name in FINAL_FIELDS:
            if name in ("bound", "lemma4_error"):
                continue  # from the theory, below: known for every point
            row[name] = math.nan if final is None else final[name]
        row["step"] = -1 if final is None else int(final["step"])
        row.update(p.theory)
        row["theory_applies"] = p.params.latency == 0 and p.params.burst is None
        rows.append(row)
    return pd.DataFrame(rows)


def _write_table(out: Path, table: pd.DataFrame) -> None:
    tmp = out / f".{SWEEP_FILE}.tmp-{os.getpid()}"
    table.to_parquet(tmp, index=False)
    os.replace(tmp, out / SWEEP_FILE)


def read(out: str | Path) -> pd.DataFrame:
    """``DIR/sweep.parquet`` as a pandas DataFrame."""
    import pandas as pd

    path = Path(out) / SWEEP_FILE
    if not path.exists():
        raise ConfigError(f"{out}: no {SWEEP_FILE} (not a sweep directory)")
    return pd.read_parquet(path)


# ------------------------------------------------------------------------------- Dask
class _Cluster:
    """A Dask client: on a fresh ``LocalCluster`` (``address`` None) or on a running scheduler."""

    def __init__(self, address: str | None, workers: int | None, connect_timeout_s: float):
        import logging

        from distributed import Client, LocalCluster

        self.cluster = None
        if address is None:
            n = workers or os.cpu_count() or 1
            # one single-threaded process per core; NUMBA_NUM_THREADS=1: the cores are the
            # workers', not a point's (the compiled engine would split a large point's rows)
            self.cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",  # this machine only
                dashboard_address="127.0.0.1:0",  # its HTTP server on a free port
                silence_logs=logging.CRITICAL,  # task errors come back with the results
                env={"NUMBA_NUM_THREADS": "1"},
            )
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=connect_timeout_s)
            except (OSError, TimeoutError, ValueError) as err:
                detail = str(err).splitlines()[0] if str(err) else type(err).__name__
                raise DatError(
                    f"--scheduler {address}: cannot reach a Dask scheduler within "
                    f"{connect_timeout_s:g} s ({detail})"
                ) from None

    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def close(self) -> None:
        try:
            self.client.close(timeout=5)
        finally:
            if self.cluster is not None:
                self.cluster.close(timeout=10)


class _Progress:
    """A rich progress bar on stderr counting points and trials (or nothing)."""

    def __init__(self, show: bool, points: int, trials: int) -> None:
        self.bar = None
        if not show:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=True,
        )
        self.bar.start()
        self.points = self.bar.add_task("points", total=points)
        self.trials = self.bar.add_task("trials", total=trials)

    def advance(self, points: int = 0, trials: int = 0) -> None:
        if self.bar is not None:
            self.bar.advance(self.points, points)
            self.bar.advance(self.trials, trials)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


@dataclass
class SweepOutcome:
    """What :func:`run` did: the table, and how many points ran, were resumed or refused."""

    table: pd.DataFrame
    ran: int
    resumed: int
    refused: int
    out: Path
    keys: tuple[str, ...]  # the grid's keys: the table's first columns, in its order


def run(
    source: str | Path | cfg_mod.Config | Mapping[str, Any] | None,
    grid: Mapping[str, Sequence[Any]] | Sequence[str],
    *,
    out: str | Path,
    sets: Sequence[str] = (),
    trials: int | None = None,
    steps: int | None = None,
    seed: int | None = None,
    scheduler: str | Any | None = None,
    workers: int | None = None,
    trials_per_task: int | None = None,
    allow_inadmissible: bool = False,
    connect_timeout_s: float = 5.0,
    progress: bool = False,
    on_point: Callable[[Point], None] | None = None,
) -> SweepOutcome:
    """Plan the sweep, reach the scheduler, run every point not already in ``out``, and write
    ``out/sweep.parquet`` (see the module docstring for the rules).

    ``grid``: {key: [values]}, or ``--grid`` strings (``"KEY=V1,V2"``).  ``scheduler``: None (a
    ``LocalCluster`` of ``workers`` processes, by default one per core), a scheduler address, or
    a ``distributed.Client`` the caller owns.  ``on_point`` is called after each point is
    written.
    """
    if not isinstance(grid, Mapping):
        grid = parse_grid(list(grid))
    sp = plan(source, grid, sets=sets, trials=trials, steps=steps, seed=seed,
              allow_inadmissible=allow_inadmissible)  # fmt: skip
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    try:
        (out / POINTS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write there: {err.strerror}") from None
    finals: dict[str, dict[str, Any]] = {}
    for p in sp.points:
        if not p.refused and (f := _read_final(out, p)) is not None:
            finals[p.key] = f
    resumed = len(finals)
    todo = [p for p in sp.points if not p.refused and p.key not in finals]
    refused = sum(p.refused for p in sp.points)
    _write_table(out, _table(sp, finals))
    if not todo:
        return SweepOutcome(_table(sp, finals), 0, resumed, refused, out, tuple(sp.grid))

    own = scheduler is None or isinstance(scheduler, str)
    cluster = _Cluster(scheduler, workers, connect_timeout_s) if own else None
    client = cluster.client if cluster is not None else scheduler
    bar = _Progress(progress, len(todo), sum(p.trials for p in todo))
    futures: list[Any] = []
    try:
        from distributed import as_completed

        n_workers = cluster.workers() if cluster is not None else _workers_of(client)
        per_task = _per_task(todo, n_workers, trials_per_task)
        by_key = {p.key: p for p in todo}
        parts: dict[str, dict[int, tuple[NDArray, NDArray]]] = {p.key: {} for p in todo}
        expected = {p.key: len(_chunks(p.trials, per_task[p.key])) for p in todo}
        owner: dict[Any, tuple[str, int, int]] = {}
        for p in todo:
            params = client.scatter(p.params, broadcast=True)
            for first, count in _chunks(p.trials, per_task[p.key]):
                fut = client.submit(
                    run_trials, params, p.config.run.steps, p.config.run.seed,
                    p.config.simulate.mode.value, _engine(p.config.simulate.engine), first, count,
                    key=f"dat-point-{p.key}-{first}", pure=False,
                )  # fmt: skip
                owner[fut.key] = (p.key, first, count)
                futures.append(fut)
        for fut in as_completed(futures):
            key, first, count = owner[fut.key]
            parts[key][first] = fut.result()
            fut.release()
            bar.advance(trials=count)
            if len(parts[key]) < expected[key]:
                continue
            p = by_key[key]
            chunks = [parts[key][f] for f in sorted(parts[key])]
            x_last = np.concatenate([c[0] for c in chunks])
            r_last = np.concatenate([c[1] for c in chunks])
            del parts[key]
            th = theory.analyse(p.params)
            final = results.final_figures(p.params, th, x_last, r_last, p.config.run.steps - 1)
            _write_point(out, p, final)
            finals[key] = asdict(final)
            _write_table(out, _table(sp, finals))
            bar.advance(points=1)
            if on_point is not None:
                on_point(p)
    finally:
        bar.close()
        for fut in futures:
            fut.cancel()
        if cluster is not None:
            cluster.close()
        _write_table(out, _table(sp, finals))
    return SweepOutcome(_table(sp, finals), len(todo), resumed, refused, out, tuple(sp.grid))


def _workers_of(client: Any) -> int:
    return max(1, len(client.scheduler_info().get("workers", {})))
