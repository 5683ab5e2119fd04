"""``dat-runtime theory``: what the paper proves about a configuration, as tables."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core import theory
from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError

__all__ = ["StageRow", "Tables", "tabulate"]


@dataclass(frozen=True)
class StageRow:
    """The stationary tracking error for n stages."""

    n: int
    bound: float  # (α/β)^n ‖r̃*‖ of theor:conv
    lemma4_error: float  # ‖r̄* 1 − x^{n,*}‖ of lem4
    last_stage: NDArray[np.float64]  # lem4's x^{n,*}, one value per agent


@dataclass(frozen=True)
class Tables:
    params: Params
    theory: theory.Theory
    violations: list[str]  # the hypotheses of lem4 / theor:conv the gains break
    r_star_mean: float  # r̄*
    r_tilde_norm: float  # ‖r̃*‖ = ‖r* − r̄* 1‖
    rows: list[StageRow]  # per stage count, ascending; the config's own n is one of them


def tabulate(params: Params, stages: Iterable[int]) -> Tables:
    """The expected graph, the gains, and per stage count in ``stages`` (plus the config's own)
    the bound of theor:conv and lem4's stationary last stage."""
    ns = sorted(set(stages) | {params.stages})
    if min(ns) < 1:
        raise ConfigError("--stages: stage counts must be >= 1")
    th = theory.analyse(params)
    r_star = params.r_star
    mean = float(r_star.mean())
    x_all = theory.lemma4(params, max(ns))
    rows = [
        StageRow(
            n=n,
            bound=theory.bound(th, r_star, n),
            lemma4_error=float(np.linalg.norm(x_all[n - 1] - mean)),
            last_stage=x_all[n - 1],
        )
        for n in ns
    ]
    return Tables(
        params=params,
        theory=th,
        violations=theory.admissibility_violations(params),
        r_star_mean=mean,
        r_tilde_norm=float(np.linalg.norm(r_star - mean)),
        rows=rows,
    )
