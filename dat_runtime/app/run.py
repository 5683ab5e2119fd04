"""``dat-runtime run``: the networked runtime on one host, started, run, stopped and summarised."""

from __future__ import annotations

from pathlib import Path

from dat_runtime import config
from dat_runtime.app.report import Report, Summary, default_out, read_summary
from dat_runtime.core.params import Params
from dat_runtime.dashboard.sink import parse_target
from dat_runtime.runtime.launcher import launch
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
    # a bad --rerun or --connect is refused before anything starts; a bad --restart, fault
    # plan or --out by launch, before it starts anything
    parse_target(rerun)
    make_config(connect=connect or ())
    res = launch(
        cfg,
        params,
        out or default_out("run"),
        overwrite=overwrite,
        all_stages=all_stages,
        connect=connect,
        rerun=rerun,
        security_dir=security_dir,
        restart=restart,
        max_restarts=max_restarts,
        router=router,
    )
    summary = read_summary(
        res.out,
        params,
        mode=f"run ({cfg.runtime.clock})",
        steps=cfg.run.steps,
        elapsed_s=res.elapsed_s,
        monitor_restarts=res.monitor_restarts,
    )
    report.summary(summary)
    return summary
