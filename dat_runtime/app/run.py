"""``dat-runtime run``: the networked runtime on one host, started, run, stopped and summarised."""

from __future__ import annotations

from pathlib import Path

from dat_runtime import config, results
from dat_runtime.app.report import Report, Summary, default_out, read_summary
from dat_runtime.core.params import Params
from dat_runtime.dashboard.sink import parse_target
from dat_runtime.runtime.fault_plan import check_plan
from dat_runtime.runtime.launcher import MONITOR_RESTARTS, check_policy, launch
from dat_runtime.runtime.signals import on_signals
from dat_runtime.transport.zenoh_transport import make_config

__all__ = ["run"]


def run(
    cfg: config.Config,
    params: Params,
    *,
    out: Path | None,
    overwrite: bool,
    all_stages: bool,
    rerun: str,
    connect: list[str] | None,
    security_dir: Path | None,
    restart: str,
    max_restarts: int,
    report: Report,
    router: bool = False,
) -> Summary:
    """Start N agent processes and the monitor (and with ``router`` a router), run ``cfg`` and
    its fault plan, stop them and report the summary the monitor wrote into ``out``.

    Raises :class:`dat_runtime.runtime.signals.Stopped` on SIGTERM or SIGINT, once every process
    it started has been shut down.
    """
    on_signals()
    # a bad --rerun, --restart, --connect or fault plan is refused before anything starts
    parse_target(rerun)
    check_policy(restart, max_restarts)
    check_plan(
        cfg,
        restart=restart,
        max_restarts=max_restarts,
        monitor_restarts=MONITOR_RESTARTS,
        router=router,
        security=security_dir is not None,
    )
    make_config(connect=connect or ())
    out = out or default_out("run")
    results.prepare_dir(out, overwrite)
    res = launch(
        cfg,
        params,
        out,
        all_stages=all_stages,
        connect=connect,
        rerun=rerun,
        security_dir=security_dir,
        restart=restart,
        max_restarts=max_restarts,
        router=router,
    )
    summary = read_summary(
        out,
        params,
        mode=f"run ({cfg.runtime.clock})",
        steps=cfg.run.steps,
        elapsed_s=res.elapsed_s,
        monitor_restarts=res.monitor_restarts,
    )
    report.summary(summary)
    return summary
