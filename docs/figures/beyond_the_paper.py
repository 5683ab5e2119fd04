"""docs/figures/beyond-the-paper.png: the tracking error against the neighbour latency d and
against the mean burst length at the same average loss (docs/beyond-the-paper.md).

    python docs/figures/beyond_the_paper.py [--trials 200] [--steps 1000] [--work DIR]

Two sweeps of the paper example on a LocalCluster (both resumable in ``--work``):

- latency: ``network.latency`` = 0 … 12 with the paper's Bernoulli p = 0.5;
- bursts: no Bernoulli drops, a Gilbert–Elliott chain per link that loses every message in its
  bad state and none in its good one, with P(bad) = 0.5 (the paper's average loss) and a mean bad
  run of L = 1/p_bad_to_good steps.  L = 2 is i.i.d. loss of probability 0.5.
"""

from __future__ import annotations

import argparse
from pathlib import Path

LATENCIES = [0, 1, 2, 3, 4, 6, 8, 12]
BURST_LENGTHS = [2, 4, 8, 16, 32, 64]


def burst(length: int) -> str:
    """The chain with P(bad) = 0.5 and a mean bad run of ``length`` steps, as a TOML table."""
    q = 1.0 / length
    return f"{{p_good_to_bad={q}, p_bad_to_good={q}, loss_good=0.0, loss_bad=1.0}}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=Path("results/beyond-the-paper"))
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("beyond-the-paper.png"))
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dat_runtime import sweep

    common = {"trials": args.trials, "steps": args.steps, "progress": True}
    lat = sweep(None, {"network.latency": LATENCIES}, out=args.work / "latency", **common)
    bursts = sweep(
        None,
        [f"network.burst={','.join(burst(n) for n in BURST_LENGTHS)}"],
        sets=["network.drop_prob=0.0"],
        out=args.work / "burst",
        **common,
    )
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, table, x, label in (
        (axes[0], lat, LATENCIES, "neighbour latency d (steps)"),
        (axes[1], bursts, BURST_LENGTHS, "mean burst length L (steps), average loss 0.5"),
    ):
        ax.errorbar(x, table["error_of_mean"], yerr=1.96 * table["error_of_mean_se"], marker="o",
                    ms=4, capsize=3, label="‖E[xⁿ − r̄1]‖ (eq3-5)")  # fmt: skip
        ax.errorbar(x, table["mean_error_norm"], yerr=1.96 * table["mean_error_norm_se"],
                    marker="s", ms=4, capsize=3, mfc="none", label="E‖xⁿ − r̄1‖")  # fmt: skip
        ref = lat.iloc[0]  # d = 0: the paper's setting, Bernoulli p = 0.5
        ax.axhline(ref["bound"], color="k", ls="--", lw=1, label="Theorem 1 bound, i.i.d. p = 0.5")
        ax.axhline(ref["lemma4_error"], color="k", ls=":", lw=1.5, label="Lemma 4, i.i.d. p = 0.5")
        ax.set_xlabel(label)
        ax.set_xscale("symlog" if x is LATENCIES else "log", base=2)
        ax.set_xticks(x, [str(v) for v in x])
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("tracking error at the last step")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"paper example beyond the paper ({args.trials} trials, {args.steps} steps; "
                 "bars ±1.96 SE)", fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")
    for name, table, x in (("d", lat, LATENCIES), ("L", bursts, BURST_LENGTHS)):
        for v, (_, row) in zip(x, table.iterrows(), strict=True):
            print(f"{name} = {v:3}: ‖E[e]‖ = {row['error_of_mean']:.4g} ± "
                  f"{row['error_of_mean_se']:.2g}, E‖e‖ = {row['mean_error_norm']:.4g} ± "
                  f"{row['mean_error_norm_se']:.2g}")  # fmt: skip


if __name__ == "__main__":
    main()
