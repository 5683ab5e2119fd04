"""``dat-runtime simulate``: the Monte Carlo simulation, its results directory and its dashboard."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from dat_runtime import config, results
from dat_runtime.app.report import Report, Summary, default_out
from dat_runtime.core import theory
from dat_runtime.core.params import Mode, Params
from dat_runtime.dashboard.aggregate import layout
from dat_runtime.dashboard.sink import RerunSink, Target, parse_target
from dat_runtime.runtime.signals import Stopped, on_signals
from dat_runtime.sim import SimResult, link_deliveries
from dat_runtime.sim import simulate as run_simulator

__all__ = ["simulate"]


def simulate(
    cfg: config.Config,
    params: Params,
    *,
    out: Path | None,
    overwrite: bool,
    all_stages: bool,
    rerun: str,
    report: Report,
) -> Summary:
    """Simulate ``cfg.simulate.trials`` trials, write the results directory ``out``, report the
    summary, then stream trial 0 to the ``rerun`` dashboard target (its stages too with
    ``all_stages``).  With ``serve`` it returns when the viewer is stopped (Ctrl-C, SIGTERM)."""
    target = parse_target(rerun)  # a bad target is refused before the simulation
    out = out or default_out("simulate")
    results.prepare_dir(out, overwrite)
    trials, steps, seed = cfg.simulate.trials, cfg.run.steps, cfg.run.seed
    mode = Mode(cfg.simulate.mode)
    th = theory.analyse(params)
    t0 = time.perf_counter()
    with report.steps(steps) as progress:
        res = run_simulator(
            params,
            trials=trials,
            steps=steps,
            seed=seed,
            mode=mode,
            all_stages=all_stages,
            engine=cfg.simulate.engine,
            progress=progress,
        )
    elapsed = time.perf_counter() - t0
    final = results.final_figures(params, th, res.x[-1], res.r[-1], steps - 1)
    results.write(
        out,
        config=cfg.model_dump(mode="json"),
        params=params,
        th=th,
        final=final,
        source={
            "source": "simulate",
            "mode": mode.value,
            "trials": trials,
            "steps": steps,
            "seed": seed,
        },
        x=res.x,
        r=res.r,
        r_hat=res.r_hat,
        stages=res.stages,
    )
    summary = Summary(params, final, mode.value, trials, steps, elapsed, out)
    report.summary(summary)
    if target.kind != "off":
        _show(res, params, summary, th, target, report, cfg)
    return summary


def _show(
    res: SimResult,
    params: Params,
    summary: Summary,
    th: theory.Theory,
    target: Target,
    report: Report,
    cfg: config.Config,
) -> None:
    """Trial 0 to the dashboard, its links' θ draws too; a served viewer runs until Ctrl-C or
    SIGTERM, then stops."""
    on_signals()  # SIGTERM too must stop a served viewer
    sink = RerunSink(
        params,
        th.ratio**params.stages,
        summary.final.lemma4_error,
        target,
        dashboard=cfg.dashboard,
        positions=layout(cfg.graph, params),
    )
    try:
        if sink.url:
            report.status(f"rerun: open {sink.url}")
        sink.log_steps(
            np.arange(summary.steps),
            res.x[:, 0],
            res.r[:, 0],
            res.r_hat[:, 0],
            None if res.stages is None else res.stages[:, 0],
        )
        sink.log_theta(link_deliveries(params, summary.steps, cfg.run.seed, trial=0))
        sink.close()
        if target.kind == "serve":
            report.status(f"rerun: serving {sink.url} — Ctrl-C to stop")
            try:
                sink.wait_viewer()
            except (KeyboardInterrupt, Stopped):
                pass
    finally:
        sink.stop_viewer()
