"""PNG figures from results directories, after the paper's Figs. 6-4, 6-5 and 6-6.

- ``fig6-4.png``: the tracking error x_i^n(k) − r̄(k) of each agent under the ``naive`` baseline (no
  Kalman filter, no predictor), one panel per results directory; it diverges with τ = 5.
- ``fig6-5.png``: the same error under the paper's algorithm (mode ``full``), one panel per results
  directory (e.g. n = 10 and n = 100): it settles, and lower for larger n.
- ``fig6-6.png``: the error against δ(k) = (α/β)^n ‖r̃(k)‖ (red).  The bound is on the error of the
  expectation (eq3-5), so the solid blue line is ‖E[r̄(k) 1 − x^n(k)]‖ over the trials; the dotted
  one, E‖r̄(k) 1 − x^n(k)‖, also carries the references' noise.

Trial 0 is drawn for the per-agent errors; the norms are averaged over all trials in the trace.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dat_runtime import results
from dat_runtime.dashboard.sink import agent_colors
from dat_runtime.errors import ConfigError

__all__ = ["plot"]


def _load(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    if not (path / "summary.json").is_file() or not (path / "trace.parquet").is_file():
        raise ConfigError(f"{path}: not a results directory (no summary.json and trace.parquet)")
    summary = results.read_summary(path)
    table = results.read_trace(path)
    cols = {c: table.column(c).to_numpy() for c in ("trial", "step", "agent", "x", "r")}
    return summary, cols


def _arrays(summary: dict, cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """x^n and r as (M, T, N)."""
    n_agents = summary["n_agents"]
    trials = int(cols["trial"].max()) + 1
    steps = len(cols["x"]) // (trials * n_agents)
    shape = (trials, steps, n_agents)
    return cols["x"].reshape(shape), cols["r"].reshape(shape)


def _title(path: Path, summary: dict) -> str:
    return (
        f"{path.name}: {summary.get('mode', 'full')}, n = {summary['stages']}, τ = {summary['tau']}"
    )


def plot(dirs: list[Path], out: Path) -> list[Path]:
    """Write the figures for ``dirs`` into ``out``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not dirs:
        raise ConfigError("plot: give at least one results directory")
    loaded = [(d, *_load(d)) for d in dirs]
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    groups = {
        "fig6-4.png": [x for x in loaded if x[1].get("mode") == "naive"],
        "fig6-5.png": [x for x in loaded if x[1].get("mode", "full") != "naive"],
    }
    for name, group in groups.items():
        if not group:
            continue
        fig, axes = plt.subplots(len(group), 1, figsize=(8, 3.2 * len(group)), squeeze=False)
        for ax, (path, summary, cols) in zip(axes[:, 0], group, strict=True):
            x, r = _arrays(summary, cols)
            err = x[0] - r[0].mean(axis=1, keepdims=True)
            for i, c in enumerate(agent_colors(summary["n_agents"])):
                ax.plot(err[:, i], color=c / 255, lw=1, label=f"agent {i}")
            ax.set_title(_title(path, summary))
            ax.set_xlabel("step k")
            ax.set_ylabel("x_i^n(k) − r̄(k)")
            if name == "fig6-4.png":
                ax.set_yscale("symlog")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=4)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        written.append(out / name)
    full = groups["fig6-5.png"]
    if full:
        fig, axes = plt.subplots(len(full), 1, figsize=(8, 3.2 * len(full)), squeeze=False)
        for ax, (path, summary, cols) in zip(axes[:, 0], full, strict=True):
            x, r = _arrays(summary, cols)
            r_bar = r.mean(axis=2, keepdims=True)
            ratio_n = summary["theory"]["ratio"] ** summary["stages"]
            mean_norm = np.linalg.norm(x - r_bar, axis=2).mean(axis=0)
            norm_mean = np.linalg.norm((x - r_bar).mean(axis=0), axis=1)
            delta = ratio_n * np.linalg.norm(r - r_bar, axis=2).mean(axis=0)
            ax.plot(norm_mean, color="tab:blue", lw=1.4, label="‖E[r̄(k) 1 − xⁿ(k)]‖ (eq3-5)")
            ax.plot(mean_norm, color="tab:blue", lw=0.8, ls=":", label="E‖r̄(k) 1 − xⁿ(k)‖")
            ax.plot(delta, color="tab:red", lw=1.2, label="δ(k) = (α/β)ⁿ ‖r̃(k)‖")
            ax.axhline(
                summary["final"]["lemma4_error"],
                color="grey",
                ls="--",
                lw=1,
                label="Lemma 4: ‖r̄* 1 − x^{n,*}‖",
            )
            ax.set_title(_title(path, summary) + f", mean of {x.shape[0]} trial(s)")
            ax.set_xlabel("step k")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "fig6-6.png", dpi=110)
        plt.close(fig)
        written.append(out / "fig6-6.png")
    return written
