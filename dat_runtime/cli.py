"""Command line: parse -> config -> one call -> exit code.

Every command takes an optional CONFIG (TOML; the embedded paper example when omitted) and
``--set dotted.key=value`` overrides.  Bad input prints ``error: <field>: <reason>`` and exits 2.
``agent``, ``monitor`` and ``router`` also read their options from ``DAT_*`` environment variables
and a Zenoh config file (:mod:`dat_runtime.settings` has the precedence).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from dat_runtime import __version__, config, settings
from dat_runtime.errors import ConfigError, DatError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Delay- and packet-drop-tolerant multi-stage distributed average tracking.",
    pretty_exceptions_enable=False,
)
out_console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # a line of text stays one line

ConfigArg = Annotated[
    Path | None,
    typer.Argument(help="TOML config (default: the embedded paper example).", show_default=False),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override a config value: dotted.key=value (TOML syntax).", show_default=False
    ),
]
RerunOpt = Annotated[
    str,
    typer.Option(
        "--rerun",
        help="Dashboard: off | 'save FILE.rrd' | 'connect URL' | 'serve [HOST[:PORT]]' | spawn.",
    ),
]
AllowOpt = Annotated[
    bool, typer.Option("--allow-inadmissible", help="Run gains outside the paper's ranges.")
]


def _version(value: bool) -> None:
    if value:
        out_console.print(f"dat-runtime {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    pass


def _load(path: Path | None, sets: list[str] | None, extra: dict[str, Any]) -> config.Config:
    overrides = list(sets or [])
    overrides += [f"{k}={v}" for k, v in extra.items() if v is not None]
    return config.load(path, overrides)


def _fmt(value: float | None, digits: int = 6) -> str:
    if value is None or value != value:  # None or NaN
        return "n/a"
    return f"{value:.{digits}g}"


@app.command()
def theory(
    config_path: ConfigArg = None,
    sets: SetOpt = None,
    stages: Annotated[
        str, typer.Option(help="Comma-separated stage counts n to tabulate.")
    ] = "1,10,100",
    allow_inadmissible: AllowOpt = False,
) -> None:
    """λ2(L̄), d̄_max, admissible gains, α/β, and per n the bound and lem4's last stage."""
    from dat_runtime.core import theory as th_mod

    cfg = _load(config_path, sets, {})
    params = config.resolve(cfg, allow_inadmissible=allow_inadmissible)
    try:
        ns = sorted({int(s) for s in stages.split(",") if s.strip()} | {params.stages})
    except ValueError:
        raise DatError(f"--stages {stages!r}: expected comma-separated integers") from None
    if not ns or min(ns) < 1:
        raise DatError("--stages: stage counts must be >= 1")
    th = th_mod.analyse(params)
    t = Table(title="Expected graph and gains", show_header=False)
    t.add_row("agents N, links |E|", f"{params.n_agents}, {len(params.edges)}")
    t.add_row("λ2(L̄)", _fmt(th.lambda2))
    t.add_row("λN(L̄)", _fmt(th.lambda_max))
    t.add_row("d̄_max", _fmt(th.d_max))
    t.add_row("ε admissible", f"(0, {_fmt(th.eps_max)})   ε = {_fmt(params.eps)}")
    t.add_row("α admissible", f"(0, {_fmt(th.alpha_max)})   α = {_fmt(params.alpha)}")
    t.add_row("k_x, k_r admissible", f"(0, 1)   k_x = {_fmt(params.k_x)}, k_r = {_fmt(params.k_r)}")
    t.add_row("β = α + ε λ2", _fmt(th.beta))
    t.add_row("α/β", _fmt(th.ratio))
    t.add_row("rate ρ(M) (eq5-15)", _fmt(th.rate))
    r_star = params.r_star
    t.add_row(
        "r̄*, ‖r̃*‖",
        f"{_fmt(r_star.mean())}, {_fmt(float(((r_star - r_star.mean()) ** 2).sum() ** 0.5))}",
    )
    out_console.print(t)
    problems = th_mod.admissibility_violations(params)
    for p in problems:
        err_console.print(f"[yellow]warning:[/] {p}")
    s = Table(title="Stationary tracking error per stage count n")
    s.add_column("n", justify="right")
    s.add_column("bound (α/β)^n ‖r̃*‖", justify="right")
    s.add_column("lem4 ‖r̄*1 − x^{n,*}‖", justify="right")
    s.add_column("lem4 x^{n,*}")
    x_all = th_mod.lemma4(params, max(ns))
    for n in ns:
        x_n = x_all[n - 1]
        err = float(((x_n - r_star.mean()) ** 2).sum() ** 0.5)
        shown = ", ".join(_fmt(v, 5) for v in x_n[:8]) + (" …" if len(x_n) > 8 else "")
        s.add_row(str(n), _fmt(th_mod.bound(th, r_star, n)), _fmt(err), shown)
    out_console.print(s)


@app.command()
def simulate(
    config_path: ConfigArg = None,
    sets: SetOpt = None,
    trials: Annotated[int | None, typer.Option(help="Monte Carlo trials M.")] = None,
    steps: Annotated[int | None, typer.Option(help="Steps T.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random draw.")] = None,
    stages: Annotated[int | None, typer.Option(help="Number of stages n.")] = None,
    mode: Annotated[
        str | None, typer.Option(help="full | naive | no-kf | no-predictor.", show_default=False)
    ] = None,
    all_stages: Annotated[bool, typer.Option(help="Record every stage in the trace.")] = False,
    engine: Annotated[
        str | None,
        typer.Option(help="numba | numpy | auto (numba when it imports).", show_default=False),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Results directory.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace results already in --out.")] = False,
    rerun: RerunOpt = "off",
    allow_inadmissible: AllowOpt = False,
) -> None:
    """Run the vectorised simulator; print the summary and write a results directory.

    ``--rerun`` streams trial 0 to the dashboard (its stages too with ``--all-stages``).
    """
    from dat_runtime import results
    from dat_runtime.core import theory as th_mod
    from dat_runtime.core.params import Mode
    from dat_runtime.sim import simulate as run_sim

    cfg = _load(
        config_path,
        sets,
        {
            "simulate.trials": trials,
            "run.steps": steps,
            "run.seed": seed,
            "algorithm.stages": stages,
            "simulate.mode": f'"{mode}"' if mode else None,
            "simulate.engine": f'"{engine}"' if engine else None,
        },
    )
    params = config.resolve(cfg, allow_inadmissible=allow_inadmissible)
    from dat_runtime.dashboard.sink import parse_target

    target = parse_target(rerun)
    out = out or Path("results") / time.strftime("simulate-%Y%m%d-%H%M%S")
    results.prepare_dir(out, overwrite)
    m_trials, t_steps, run_seed = cfg.simulate.trials, cfg.run.steps, cfg.run.seed
    sim_mode = Mode(cfg.simulate.mode)
    th = th_mod.analyse(params)

    t0 = time.perf_counter()
    with Progress(
        TextColumn("simulating"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} steps"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as bar:
        task = bar.add_task("sim", total=t_steps)
        res = run_sim(
            params,
            trials=m_trials,
            steps=t_steps,
            seed=run_seed,
            mode=sim_mode,
            all_stages=all_stages,
            engine=cfg.simulate.engine,
            progress=lambda k: bar.update(task, completed=k),
        )
    elapsed = time.perf_counter() - t0
    final = results.final_figures(params, th, res.x[-1], res.r[-1], t_steps - 1)
    results.write(
        out,
        config=cfg.model_dump(mode="json"),
        params=params,
        th=th,
        final=final,
        source={
            "source": "simulate",
            "mode": sim_mode.value,
            "trials": m_trials,
            "steps": t_steps,
            "seed": run_seed,
        },
        x=res.x,
        r=res.r,
        r_hat=res.r_hat,
        stages=res.stages,
    )
    _print_summary(final, params, sim_mode.value, m_trials, t_steps, elapsed, out)
    if target.kind != "off":
        from dat_runtime.runtime.signals import on_signals

        on_signals()  # SIGTERM too must stop a served viewer
        sink = _open_sink(params, th, final, target)
        try:
            sink.log_steps(
                np.arange(t_steps),
                res.x[:, 0],
                res.r[:, 0],
                res.r_hat[:, 0],
                None if res.stages is None else res.stages[:, 0],
            )
            sink.close()
            _keep_serving(sink)
        finally:
            sink.stop_viewer()


def _open_sink(params: Any, th: Any, final: Any, target: Any) -> Any:
    from dat_runtime.dashboard.sink import RerunSink

    sink = RerunSink(params, th.ratio**params.stages, final.lemma4_error, target)
    if sink.url:
        err_console.print(f"rerun: open {sink.url}", markup=False, highlight=False)
    return sink


def _keep_serving(sink: Any) -> None:
    """With ``--rerun serve`` the viewer runs until Ctrl-C (or SIGTERM), then stops."""
    from dat_runtime.runtime.signals import Stopped

    viewer = getattr(sink, "_viewer", None)
    if viewer is None:
        return
    err_console.print(f"rerun: serving {sink.url} — Ctrl-C to stop", markup=False, highlight=False)
    try:
        viewer.wait()
    except (KeyboardInterrupt, Stopped):
        pass
    finally:
        sink.stop_viewer()


ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447.",
        show_default=False,
    ),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--listen",
        help="Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.",
        show_default=False,
    ),
]
ZenohConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--zenoh-config",
        help="A Zenoh JSON5 config file to start from (also $ZENOH_CONFIG).",
        show_default=False,
    ),
]
ZenohModeOpt = Annotated[
    str | None,
    typer.Option(
        "--zenoh-mode",
        help="peer or client (connect to a router); default: the Zenoh config file's, else peer.",
        show_default=False,
    ),
]
AnnounceOpt = Annotated[bool, typer.Option("--announce", hidden=True)]
HeartbeatOpt = Annotated[
    Path | None,
    typer.Option(
        help="Write a heartbeat file here from the main loop (`dat-runtime health` checks it).",
        show_default=False,
    ),
]
HeartbeatSOpt = Annotated[float, typer.Option(help="Seconds between heartbeat writes.")]

# command-line parameters whose settings field has another name; the launcher's protocol options
_FIELD = {"config_path": "config", "agent_id": "id", "announce": None, "wait_go": None}


def _settings(ctx: typer.Context, cls: type) -> Any:
    """The command's settings: what the command line gave, over DAT_* and ZENOH_CONFIG."""
    given = {  # click's ParameterSource, by name (typer may bundle its own click)
        _FIELD.get(name, name): value
        for name, value in ctx.params.items()
        if _FIELD.get(name, name) and ctx.get_parameter_source(name).name == "COMMANDLINE"
    }
    return settings.load(cls, given)


def _network(s: Any, mode: str | None):
    from dat_runtime.runtime.session import Network

    return Network(
        mode=mode,
        listen=s.listen,
        connect=s.connect,
        config_file=str(s.zenoh_config) if s.zenoh_config else None,
    )


class _LiveLine:
    """Live progress of a networked run on stderr: step, error ‖r̄ 1 − x^n‖ and the bound δ."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.tty = sys.stderr.isatty()
        self._last_tenth = -1

    def __call__(self, live) -> None:
        if live.step < 0:
            return
        text = (
            f"step {live.step + 1}/{self.steps}  error {_fmt(live.error, 4)}  "
            f"bound δ {_fmt(live.delta, 4)}"
        )
        if self.tty:
            sys.stderr.write("\r" + text.ljust(70))
            if live.step + 1 == self.steps:
                sys.stderr.write("\n")
        else:
            tenth = (10 * (live.step + 1)) // self.steps
            if tenth > self._last_tenth:
                self._last_tenth = tenth
                sys.stderr.write(text + "\n")
        sys.stderr.flush()


@app.command()
def agent(
    ctx: typer.Context,
    config_path: ConfigArg = None,
    agent_id: Annotated[
        str | None,
        typer.Option(
            "--id",
            help="This agent's id (0-based), or 'hostname': the StatefulSet ordinal of the host "
            "name (agents-3 is 3).",
            show_default=False,
        ),
    ] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    sets: SetOpt = None,
    allow_inadmissible: AllowOpt = False,
    announce: AnnounceOpt = False,
    wait_go: Annotated[bool, typer.Option("--wait-go", hidden=True)] = False,
    expect_monitor: Annotated[
        bool, typer.Option(help="Wait until a monitor subscribes to the telemetry before starting.")
    ] = False,
    heartbeat: HeartbeatOpt = None,
    heartbeat_s: HeartbeatSOpt = 1.0,
    rejoin: Annotated[
        bool,
        typer.Option(help="Join a run under way at its current step, with fresh state."),
    ] = False,
) -> None:
    """Run one agent: its filter, predictor and consensus, exchanging predictions over Zenoh.

    Every option can also be set as DAT_<OPTION> (DAT_ID, DAT_CONNECT, ...; see the README).
    """
    from dat_runtime.runtime.agent_exec import exec_agent
    from dat_runtime.runtime.agent_process import AgentPlan, AgentSpec
    from dat_runtime.runtime.signals import Stopped, on_signals

    on_signals(die_with_parent=announce)
    try:
        s = _settings(ctx, settings.AgentSettings)
        agent_id = s.agent_id()
        cfg = _load(s.config, list(s.sets), {})
        params = config.resolve(cfg, allow_inadmissible=s.allow_inadmissible)
        plan = AgentPlan(
            AgentSpec.of(cfg),
            params,
            agent_id,
            _network(s, s.zenoh_mode),
            announce=announce,
            wait_go=wait_go,
            expect_monitor=s.expect_monitor,
            heartbeat=s.heartbeat,
            heartbeat_s=s.heartbeat_s,
            rejoin=s.rejoin,
        )
    except Stopped:
        sys.exit(143)
    exec_agent(plan)  # validated: the agent itself runs in a lean process (same PID)


@app.command()
def monitor(
    ctx: typer.Context,
    config_path: ConfigArg = None,
    out: Annotated[Path | None, typer.Option(help="Results directory.")] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    sets: SetOpt = None,
    all_stages: Annotated[bool, typer.Option(help="Record every stage in the trace.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace results already in --out.")] = False,
    idle_timeout: Annotated[
        float, typer.Option(help="Give up after this many quiet seconds.")
    ] = 30.0,
    rerun: RerunOpt = "off",
    allow_inadmissible: AllowOpt = False,
    announce: AnnounceOpt = False,
    resume: Annotated[
        bool,
        typer.Option(
            help="Restart after a crash: replay the journal in --out, recover the rest from "
            "the agents' telemetry caches, replace the results there."
        ),
    ] = False,
    heartbeat: HeartbeatOpt = None,
    heartbeat_s: HeartbeatSOpt = 1.0,
) -> None:
    """Collect every agent's telemetry, show progress, write the results directory.

    Every option can also be set as DAT_<OPTION> (DAT_OUT, DAT_RERUN, ...; see the README).
    """
    from dat_runtime import results
    from dat_runtime.dashboard.monitor_feed import MonitorFeed
    from dat_runtime.dashboard.sink import parse_target
    from dat_runtime.runtime.monitor_service import Monitor
    from dat_runtime.runtime.signals import on_signals

    on_signals(die_with_parent=announce)
    s = _settings(ctx, settings.MonitorSettings)
    cfg = _load(s.config, list(s.sets), {})
    params = config.resolve(cfg, allow_inadmissible=s.allow_inadmissible)
    target = parse_target(s.rerun)
    out = s.out or Path("results") / time.strftime("run-%Y%m%d-%H%M%S")
    results.prepare_dir(out, s.overwrite or s.resume)
    from dat_runtime.runtime import journal

    if (out / journal.NAME).exists() and not (s.overwrite or s.resume):
        raise ConfigError(
            f"--out {out}: holds a monitor's journal; pass --resume to continue that run or "
            "--overwrite to start afresh"
        )
    asm, complete = Monitor(
        cfg,
        params,
        _network(s, s.zenoh_mode),
        out,
        announce=announce,
        idle_timeout_s=s.idle_timeout,
        all_stages=s.all_stages,
        progress=_LiveLine(cfg.run.steps),
        dashboard=None if target.kind == "off" else MonitorFeed(target),
        resume=s.resume,
        heartbeat=s.heartbeat,
        heartbeat_s=s.heartbeat_s,
    ).run()
    if not complete:
        err_console.print(
            f"monitor: incomplete run, {asm.missing()} (step, agent) records missing "
            f"({asm.missing_ranges()})",
            markup=False,
            highlight=False,
        )
    err_console.print(f"monitor: results written to {out}/", markup=False, highlight=False)


@app.command()
def router(
    ctx: typer.Context,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    announce: AnnounceOpt = False,
    heartbeat: HeartbeatOpt = None,
    heartbeat_s: HeartbeatSOpt = 1.0,
) -> None:
    """A Zenoh router in Python for runs across machines (agents use --zenoh-mode client).

    It listens on --listen, else the Zenoh config file's endpoints, else tcp/127.0.0.1:7447.
    Every option can also be set as DAT_<OPTION> (DAT_LISTEN, ...; see the README).
    """
    from dat_runtime.runtime.router import router_main
    from dat_runtime.runtime.signals import on_signals

    on_signals(die_with_parent=announce)
    s = _settings(ctx, settings.RouterSettings)
    router_main(
        _network(s, "router"), announce=announce, heartbeat=s.heartbeat, heartbeat_s=s.heartbeat_s
    )


@app.command()
def health(
    path: Annotated[
        Path | None,
        typer.Argument(help="The heartbeat file (default: $DAT_HEARTBEAT).", show_default=False),
    ] = None,
) -> None:
    """Exit 0 if an agent's, the monitor's or a router's heartbeat file is fresh, else 1.

    The process writes it from its main loop (--heartbeat), so a fresh file means the loop is
    advancing: a container HEALTHCHECK or a Kubernetes probe.
    """
    from dat_runtime.runtime.health import check

    where = path or os.environ.get("DAT_HEARTBEAT")
    if not where:
        raise DatError("health: no heartbeat file: give PATH or set DAT_HEARTBEAT")
    state = check(where)
    (out_console if state.healthy else err_console).print(
        ("healthy: " if state.healthy else "unhealthy: ") + state.message,
        markup=False,
        highlight=False,
    )
    if not state.healthy:
        raise typer.Exit(1)


@app.command()
def run(
    config_path: ConfigArg = None,
    sets: SetOpt = None,
    steps: Annotated[int | None, typer.Option(help="Steps T.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random draw.")] = None,
    stages: Annotated[int | None, typer.Option(help="Number of stages n.")] = None,
    clock: Annotated[
        str | None, typer.Option(help="lockstep | realtime.", show_default=False)
    ] = None,
    period_ms: Annotated[float | None, typer.Option(help="Realtime step period.")] = None,
    all_stages: Annotated[bool, typer.Option(help="Record every stage in the trace.")] = False,
    out: Annotated[Path | None, typer.Option(help="Results directory.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace results already in --out.")] = False,
    rerun: RerunOpt = "off",
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            help="Further endpoint every process connects to (repeatable).",
            show_default=False,
        ),
    ] = None,
    security_dir: Annotated[
        Path | None,
        typer.Option(
            "--security-dir",
            help="Secured run: every process a client of the router of this `security init` "
            "directory, each with its own certificate.",
            show_default=False,
        ),
    ] = None,
    restart: Annotated[
        str,
        typer.Option(
            help="never | on-failure: restart an agent process that dies, to rejoin the run."
        ),
    ] = "never",
    max_restarts: Annotated[int, typer.Option(help="Restarts allowed per agent.")] = 3,
    allow_inadmissible: AllowOpt = False,
) -> None:
    """Start N agent processes and the monitor on this host, run, stop them, print the summary."""
    from dat_runtime import results
    from dat_runtime.runtime.launcher import check_policy, launch
    from dat_runtime.runtime.signals import Stopped, on_signals

    on_signals()
    cfg = _load(
        config_path,
        sets,
        {
            "run.steps": steps,
            "run.seed": seed,
            "algorithm.stages": stages,
            "runtime.clock": f'"{clock}"' if clock else None,
            "runtime.period_ms": period_ms,
        },
    )
    if allow_inadmissible:
        cfg = config.from_dict(
            {
                **cfg.model_dump(mode="json"),
                "algorithm": {**cfg.algorithm.model_dump(), "allow_inadmissible": True},
            }
        )
    params = config.resolve(cfg)
    from dat_runtime.dashboard.sink import parse_target

    parse_target(rerun)  # refuse a bad --rerun before anything starts
    check_policy(restart, max_restarts)
    out = out or Path("results") / time.strftime("run-%Y%m%d-%H%M%S")
    results.prepare_dir(out, overwrite)
    try:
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
        )
    except Stopped as why:
        err_console.print(
            f"stopped ({why}); every agent and the monitor were shut down",
            markup=False,
            highlight=False,
        )
        sys.exit(130)
    summary = results.read_summary(out)
    from dat_runtime.results import Final

    final = Final(
        **summary["final"]
        | {k: (float("nan") if v is None else v) for k, v in summary["final"].items()}
    )
    _print_summary(
        final, params, f"run ({cfg.runtime.clock})", 1, cfg.run.steps, res.elapsed_s, out
    )
    net = summary["network"]["per_agent"]
    out_console.print(
        f"network: injected drops {sum(net['injected_drops'])}, lost {sum(net['lost'])}, "
        f"late {sum(net['late'])}, invalid {sum(net['invalid'])}; "
        f"missing telemetry {summary['network']['missing_telemetry']}",
        markup=False,
        highlight=False,
    )
    rec = summary.get("recovery", {})
    if res.monitor_restarts:
        out_console.print(
            f"monitor: restarted {res.monitor_restarts} time(s); (step, agent) records "
            f"replayed from its journal {rec.get('records_from_journal')}, recovered from the "
            f"agents' telemetry caches {rec.get('records_recovered')}",
            markup=False,
            highlight=False,
        )

    _print_faults(summary.get("faults"))


def _print_faults(faults: dict | None) -> None:
    """The launcher's fault summary: agent processes that failed, restarts, rejoins."""
    if not faults or not faults["agent_failures"]:
        return
    t = Table(
        title=f"faults: {faults['agent_failures']} agent failures, "
        f"{faults['agent_failures_survived']} survived (restart {faults['restart_policy']})"
    )
    cols = ("agent", "exit statuses", "restarts", "rejoined at", "finished", "seen gone/back")
    for col in cols:
        t.add_column(col, justify="right")
    for a in faults["per_agent"]:
        if a["failures"]:
            t.add_row(
                str(a["agent"]),
                ", ".join(map(str, a["exit_statuses"])),
                str(a["restarts"]),
                "" if a["rejoined_at"] is None else f"step {a['rejoined_at']}",
                "yes" if a["finished"] else "no",
                f"{a['neighbours_saw_gone']}/{a['neighbours_saw_back']}",
            )
    out_console.print(t)


security_app = typer.Typer(
    no_args_is_help=True, help="Certificates and Zenoh configs for a secured deployment."
)
app.add_typer(security_app, name="security")


@security_app.command("init")
def security_init(
    agents: Annotated[int, typer.Option("--agents", help="Number of agents N.")] = ...,
    out: Annotated[Path, typer.Option("--out", help="Directory to write into.")] = ...,
    hosts: Annotated[
        list[str] | None,
        typer.Option(
            "--hosts",
            help="Further host name or IP in every certificate (repeatable; localhost and "
            "127.0.0.1 always are).",
            show_default=False,
        ),
    ] = None,
    router: Annotated[
        list[str] | None,
        typer.Option(
            "--router",
            help="Endpoint the monitor and agents connect to (repeatable; default "
            "tls/127.0.0.1:7447).",
            show_default=False,
        ),
    ] = None,
    router_listen: Annotated[
        list[str] | None,
        typer.Option(
            "--router-listen",
            help="Endpoint the router listens on (repeatable; default: the --router ones).",
            show_default=False,
        ),
    ] = None,
    run_name: Annotated[
        str, typer.Option("--run", help="Restrict the policy to this run name (*: any run).")
    ] = "*",
    days: Annotated[int, typer.Option(help="Validity of the certificates in days.")] = 365,
    overwrite: Annotated[bool, typer.Option(help="Replace a CA already in --out.")] = False,
) -> None:
    """A CA, a certificate per agent, the monitor and the router, and their Zenoh configs:
    mTLS, and an access-control policy under which agent i publishes only on its own keys."""
    from dat_runtime import security

    written = security.init(
        out,
        agents,
        hosts=hosts or (),
        router=router or (),
        router_listen=router_listen or (),
        run=run_name,
        days=days,
        overwrite=overwrite,
    )
    out_console.print(
        f"wrote {len(written)} files to {out.resolve()}/: start the router with "
        f"`dat-runtime router --zenoh-config {out}/router.json5`, then "
        f"`dat-runtime run --security-dir {out}` (or each process with its own "
        f"--zenoh-config); keep ca-key.pem offline",
        markup=False,
        highlight=False,
    )


@app.command()
def plot(
    dirs: Annotated[list[Path], typer.Argument(help="Results directories (simulate or run).")],
    out: Annotated[Path, typer.Option(help="Directory for the PNG figures.")] = Path("figures"),
) -> None:
    """PNG figures after the paper's Figs. 6-4 (naive), 6-5 (error) and 6-6 (error against δ)."""
    from dat_runtime.dashboard.plots import plot as make_plots

    if out.exists() and not out.is_dir():
        raise DatError(f"--out {out}: exists and is not a directory")
    for path in make_plots(list(dirs), out):
        out_console.print(f"wrote {path}", markup=False, highlight=False)


def _print_summary(
    final: Any, params: Any, mode: str, trials: int, steps: int, elapsed: float, out: Path
) -> None:
    t = Table(
        title=f"{mode}: N={params.n_agents}, n={params.stages}, τ={params.tau}, "
        f"M={trials} trials, T={steps} steps ({elapsed:.2f} s)"
    )
    t.add_column("figure at the last step")
    t.add_column("value", justify="right")
    t.add_column("MC std. error", justify="right")
    t.add_row(
        escape("‖E[x^n − r̄ 1]‖ (eq3-5)"), _fmt(final.error_of_mean), _fmt(final.error_of_mean_se)
    )
    t.add_row("E‖x^n − r̄ 1‖", _fmt(final.mean_error_norm), _fmt(final.mean_error_norm_se))
    t.add_row("lem4 prediction ‖r̄*1 − x^{n,*}‖", _fmt(final.lemma4_error), "")
    t.add_row("theor:conv bound (α/β)^n ‖r̃*‖", _fmt(final.bound), "")
    t.add_row("δ(k) = (α/β)^n ‖r̃(k)‖ (mean)", _fmt(final.delta), "")
    t.add_row("max_i |mean x_i^n − x_i^{n,*}| / SE", _fmt(final.max_lemma4_z, 3), "")
    out_console.print(t)
    if trials == 1:
        out_console.print(
            "one trial: the expectation of eq3-5 is that run's own error, noise included; "
            "`dat-runtime simulate --trials M` estimates it (and its standard error) over M runs",
            markup=False,
            highlight=False,
        )
    out_console.print(f"results written to {out}/ (summary.json, trace.parquet)")


def main() -> None:
    """Entry point: usage errors are typer's (exit 2); our own errors print one line, exit 2."""
    try:
        app()
    except DatError as err:
        sys.stderr.write(f"error: {err}\n")
        sys.exit(2)
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)


if __name__ == "__main__":
    main()
