"""``dat-runtime plot SWEEP_DIR``: each swept parameter against the final tracking error.

One PNG per numeric grid key X: ‖E[x^n − r̄ 1]‖ at the last step against X with error bars of
±1.96 Monte Carlo standard errors, one line per value of the other grid keys, and, in the same
colour, Theorem 1's bound (α/β)^n ‖r̃*‖ (dashed) and Lemma 4's ‖r̄* 1 − x^{n,*}‖ (dotted).
Refused and unfinished points are left out.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dat_runtime.errors import ConfigError

__all__ = ["is_sweep", "plot_sweep", "sweep_keys"]

_Z = 1.96  # the error bars: a 95 % normal interval of the Monte Carlo mean


def is_sweep(path: Path) -> bool:
    """Whether ``path`` is a sweep directory (it holds sweep.parquet)."""
    from dat_runtime.sweeps import SWEEP_FILE

    return (Path(path) / SWEEP_FILE).is_file()


def sweep_keys(table: Any) -> list[str]:
    """The grid keys of a sweep table: its columns that are config keys (dotted)."""
    return [c for c in table.columns if "." in c]


def _numeric(series: Any) -> bool:
    import pandas as pd

    return pd.api.types.is_numeric_dtype(series) and not pd.api.types.is_bool_dtype(series)


def _label(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def plot_sweep(sweep_dir: Path, out: Path, dpi: int = 110) -> list[Path]:
    """Write ``sweep-<key>.png`` into ``out`` for each numeric grid key; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dat_runtime.sweeps import read

    table = read(sweep_dir)
    keys = sweep_keys(table)
    done = table[table["status"] == "done"]
    if done.empty:
        raise ConfigError(f"{sweep_dir}: no finished point to plot")
    xs = [k for k in keys if _numeric(table[k]) and table[k].nunique() > 1]
    if not xs:
        raise ConfigError(f"{sweep_dir}: no numeric grid key with two values or more to plot")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for x in xs:
        others = [k for k in keys if k != x]
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        groups = done.groupby(others, sort=True) if others else [((), done)]
        for i, (values, g) in enumerate(groups):
            g = g.sort_values(x)
            values = values if isinstance(values, tuple) else (values,)
            pairs = zip(others, values, strict=True)
            name = ", ".join(f"{_label(k)} = {_show(v)}" for k, v in pairs)
            colour = f"C{i % 10}"
            ax.errorbar(g[x], g["error_of_mean"], yerr=_Z * g["error_of_mean_se"].fillna(0.0),
                        color=colour, marker="o", ms=4, capsize=3,
                        label=name or "simulation")  # fmt: skip
            ax.plot(g[x], g["bound"], color=colour, ls="--", lw=1)
            ax.plot(g[x], g["lemma4_error"], color=colour, ls=":", lw=1.5)
        ax.plot([], [], color="k", ls="--", lw=1, label="Theorem 1 bound (α/β)ⁿ‖r̃*‖")
        ax.plot([], [], color="k", ls=":", lw=1.5, label="Lemma 4 ‖r̄*1 − xⁿ*‖")
        ax.set_xlabel(x)
        ax.set_ylabel("‖E[xⁿ − r̄1]‖ at the last step")
        ax.set_yscale("log")
        steps, trials = int(done["steps"].iloc[0]), int(done["trials"].iloc[0])
        ax.set_title(f"final tracking error against {_label(x)} ({trials} trials, {steps} steps;"
                     f" bars ±{_Z} SE)", fontsize=10)  # fmt: skip
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"sweep-{x.replace('.', '_')}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written.append(path)
    return written


def _show(value: Any) -> str:
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return value if isinstance(value, str) else json.dumps(value)
