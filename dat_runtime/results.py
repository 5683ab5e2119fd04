"""The results directory — a contract shared by ``simulate`` and the networked ``run``.

``summary.json``
    the fully resolved config, the graph (``edges``, ``drop_prob``), ``tau``, ``stages``, ``gains``,
    ``reference_limit`` (r*), the ``theory`` numbers and the ``final`` figures.
``trace.parquet``
    long format, one row per (trial, step, agent): ``trial``, ``step``, ``agent`` (int32), ``x``
    (last stage x_i^n), ``r`` (true reference), ``r_hat`` (the reference estimate used), and with
    ``--all-stages`` ``x_1`` … ``x_n``.  Rows are ordered by trial, then step, then agent.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import theory
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError

__all__ = ["Final", "final_figures", "read_summary", "read_trace", "write"]

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Final:
    """Tracking figures at the last recorded step (Monte Carlo over trials)."""

    step: int
    error_of_mean: float  # ‖E[x^n(k) − r̄(k) 1]‖₂, the quantity of eq3-5
    error_of_mean_se: float  # its Monte Carlo standard error (delta method; NaN for one trial)
    mean_error_norm: float  # E‖x^n(k) − r̄(k) 1‖₂
    mean_error_norm_se: float
    delta: float  # E[(α/β)^n ‖r̃(k)‖₂], the paper's δ(k) of Fig. 6-6
    lemma4_error: float  # ‖r̄* 1 − x^{n,*}‖₂ predicted by lem4
    bound: float  # (α/β)^n ‖r̃*‖₂ of theor:conv
    max_lemma4_z: float  # max over agents of |mean x_i^n(k) − x_i^{n,*}| / SE (NaN for one trial)


def _se(samples: NDArray[np.float64]) -> float:
    m = samples.shape[0]
    return float(samples.std(ddof=1) / math.sqrt(m)) if m > 1 else math.nan


def final_figures(
    params: Params,
    th: theory.Theory,
    x_last: NDArray[np.float64],
    r_last: NDArray[np.float64],
    step: int,
    x_star: NDArray[np.float64] | None = None,
) -> Final:
    """Figures at one step from (M, N) samples of x^n and r; ``x_star``: lem4's last stage, if
    already computed (``theory.lemma4(params)[-1]``)."""
    err = x_last - r_last.mean(axis=1, keepdims=True)  # (M, N)
    mean_err = err.mean(axis=0)
    eom = float(np.linalg.norm(mean_err))
    # delta method: ‖ē‖ ≈ projection of each trial's error on the direction of ē
    proj = err @ (mean_err / eom) if eom > 0 else err[:, 0] * 0.0
    norms = np.linalg.norm(err, axis=1)
    r_tilde = np.linalg.norm(r_last - r_last.mean(axis=1, keepdims=True), axis=1)
    if x_star is None:
        x_star = theory.lemma4(params)[-1]
    r_star = params.r_star
    m = x_last.shape[0]
    if m > 1:
        se_agent = x_last.std(axis=0, ddof=1) / math.sqrt(m)
        z = np.abs(x_last.mean(axis=0) - x_star) / np.where(se_agent > 0, se_agent, np.inf)
        max_z = float(z.max())
    else:
        max_z = math.nan
    return Final(
        step=step,
        error_of_mean=eom,
        error_of_mean_se=_se(proj),
        mean_error_norm=float(norms.mean()),
        mean_error_norm_se=_se(norms),
        delta=float(th.ratio**params.stages * r_tilde.mean()),
        lemma4_error=float(np.linalg.norm(r_star.mean() - x_star)),
        bound=theory.bound(th, r_star, params.stages),
        max_lemma4_z=max_z,
    )


def _finite(value: Any) -> Any:
    """JSON has no NaN: write null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def prepare_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if (out / "summary.json").exists() and not overwrite:
        raise ConfigError(f"--out {out}: already holds results; choose another or pass --overwrite")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write there: {err.strerror}") from None


def write(
    out: Path,
    *,
    config: dict[str, Any],
    params: Params,
    th: theory.Theory,
    final: Final,
    source: dict[str, Any],
    x: NDArray[np.float64],
    r: NDArray[np.float64],
    r_hat: NDArray[np.float64],
    stages: NDArray[np.float64] | None = None,
    x_star: NDArray[np.float64] | None = None,
) -> None:
    """Write summary.json and trace.parquet from (T, M, N) arrays (``stages``: (T, M, N, n));
    ``x_star`` as for :func:`final_figures`."""
    write_summary(
        out, config=config, params=params, th=th, final=final, source=source, x_star=x_star
    )
    write_trace(out / "trace.parquet", x, r, r_hat, stages)


def write_summary(
    out: Path,
    *,
    config: dict[str, Any],
    params: Params,
    th: theory.Theory,
    final: Final,
    source: dict[str, Any],
    x_star: NDArray[np.float64] | None = None,
) -> None:
    """Write summary.json alone (a sweep's point directory holds no trace); ``x_star`` as for
    :func:`final_figures`."""
    if x_star is None:
        x_star = theory.lemma4(params)[-1]
    summary = {
        "format": "dat-runtime/results",
        "format_version": FORMAT_VERSION,
        **source,
        "config": config,
        "n_agents": params.n_agents,
        "edges": params.edges.tolist(),
        "drop_prob": params.drop_prob.tolist(),
        "drop_model": params.drop_model,
        "tau": params.tau,
        "stages": params.stages,
        "gains": {
            "epsilon": params.eps,
            "alpha": params.alpha,
            "k_x": params.k_x,
            "k_r": params.k_r,
        },
        "reference_limit": params.r_star.tolist(),
        "theory": {**asdict(th), "lemma4_last_stage": x_star.tolist(), "bound": final.bound},
        "final": asdict(final),
    }
    (out / "summary.json").write_text(json.dumps(_finite(summary), indent=2) + "\n")


def write_trace(
    path: Path,
    x: NDArray[np.float64],
    r: NDArray[np.float64],
    r_hat: NDArray[np.float64],
    stages: NDArray[np.float64] | None = None,
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    steps, trials, n_agents = x.shape
    idx = np.indices((trials, steps, n_agents), dtype=np.int32).reshape(3, -1)

    def long(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.ascontiguousarray(a.transpose(1, 0, 2)).ravel()

    cols = {
        "trial": idx[0],
        "step": idx[1],
        "agent": idx[2],
        "x": long(x),
        "r": long(r),
        "r_hat": long(r_hat),
    }
    if stages is not None:
        for p in range(stages.shape[3]):
            cols[f"x_{p + 1}"] = long(stages[..., p])
    pq.write_table(pa.table(cols), path)


def read_summary(out: Path) -> dict[str, Any]:
    return json.loads((Path(out) / "summary.json").read_text())


def read_trace(out: Path) -> Any:
    """trace.parquet as a pyarrow Table."""
    import pyarrow.parquet as pq

    return pq.read_table(Path(out) / "trace.parquet")
