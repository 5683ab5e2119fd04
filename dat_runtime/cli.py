"""Command line: parse -> config -> one call -> exit code.

Every command parses its options, loads its config and makes one call: into the application
layer (:mod:`dat_runtime.app`), which does the orchestration and prints nothing, or, for
``agent``, ``monitor`` and ``router``, into the runtime.  This module prints: one output helper
(:func:`say`) for lines of text, rich tables for figures.

Every command takes an optional CONFIG (TOML; the embedded paper example when omitted) and
``--set dotted.key=value`` overrides.  Bad input, a usage error included, prints one line,
``error: <field>: <reason>``, and exits 2.  ``agent``, ``monitor`` and ``router`` also read their
options from ``DAT_*`` environment variables and a Zenoh config file (:mod:`dat_runtime.settings`
has the precedence).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from typer.core import TyperCommand

from dat_runtime import __version__, config, settings, sweeps
from dat_runtime.app import agent as agent_app
from dat_runtime.app import monitor as monitor_app
from dat_runtime.app import run as run_app
from dat_runtime.app import theory as theory_app
from dat_runtime.app.report import Summary
from dat_runtime.dashboard.monitor_feed import MonitorFeed
from dat_runtime.dashboard.plots import plot as make_plots
from dat_runtime.dashboard.sink import parse_target
from dat_runtime.errors import ConfigError, DatError
from dat_runtime.runtime.agent_exec import exec_agent
from dat_runtime.runtime.agent_process import AgentPlan
from dat_runtime.runtime.health import check
from dat_runtime.runtime.monitor_service import Monitor
from dat_runtime.runtime.router import router_main
from dat_runtime.runtime.session import Network
from dat_runtime.runtime.signals import Stopped, on_signals
from dat_runtime.sweep_plot import is_sweep, plot_sweep
from dat_runtime.transport.ids import pool_ids

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Delay- and packet-drop-tolerant multi-stage distributed average tracking.",
    pretty_exceptions_enable=False,
)
out_console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # a line of text stays one line


def say(text: str, *, err: bool = False, style: str | None = None) -> None:
    """Print one line as it is (no rich markup, no highlighting): on stdout, or with ``err`` on
    stderr (status lines, warnings)."""
    (err_console if err else out_console).print(text, markup=False, highlight=False, style=style)


class _Terminal:
    """The application layer's :class:`~dat_runtime.app.report.Report` on this terminal."""

    def status(self, text: str) -> None:
        say(text, err=True)

    @contextmanager
    def steps(self, total: int) -> Iterator[Callable[[int], None]]:
        with Progress(
            TextColumn("simulating"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=err_console,
            transient=True,
            disable=not err_console.is_terminal,  # a bar is for a person watching
        ) as bar:
            task = bar.add_task("steps", total=total)
            yield lambda done: bar.update(task, completed=done)

    def summary(self, summary: Summary) -> None:
        _print_summary(summary)


# -- --rerun KIND ARG as two words -------------------------------------------------------------

_HOST = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?)(:\d{1,5})?")


def _takes(kind: str, word: str) -> bool:
    """Whether ``word``, typed after ``--rerun KIND``, is KIND's argument."""
    if word.startswith("-"):
        return False
    if kind in ("save", "connect"):  # these always take one: the file, the URL
        return True
    # serve's is optional: HOST[:PORT], never a CONFIG file
    return (
        kind == "serve"
        and _HOST.fullmatch(word) is not None
        and not word.endswith(".toml")
        and not os.path.exists(word)
    )


def join_rerun(args: list[str]) -> list[str]:
    """``--rerun save FILE.rrd`` (``connect URL``, ``serve HOST[:PORT]``) typed as two words
    becomes the one value ``--rerun 'save FILE.rrd'``; ``--rerun=save FILE.rrd`` too."""
    out: list[str] = []
    i = 0
    while i < len(args):
        word = args[i]
        if word == "--":
            return out + args[i:]
        if word == "--rerun" and i + 2 < len(args) and _takes(args[i + 1], args[i + 2]):
            out += [word, f"{args[i + 1]} {args[i + 2]}"]
            i += 3
            continue
        kind = word.removeprefix("--rerun=")
        if kind != word and i + 1 < len(args) and _takes(kind, args[i + 1]):
            out.append(f"--rerun={kind} {args[i + 1]}")
            i += 2
            continue
        out.append(word)
        i += 1
    return out


class _RerunCommand(TyperCommand):
    """A command with ``--rerun``: its value may be typed as two words."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        return super().parse_args(ctx, join_rerun(args))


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
        help="Dashboard: off | save FILE.rrd | connect URL | serve [HOST[:PORT]] | spawn.",
    ),
]
AllowOpt = Annotated[
    bool, typer.Option("--allow-inadmissible", help="Run gains outside the paper's ranges.")
]
OutOpt = Annotated[Path | None, typer.Option(help="Results directory.")]
OverwriteOpt = Annotated[bool, typer.Option(help="Replace results already in --out.")]
AllStagesOpt = Annotated[bool, typer.Option(help="Record every stage in the trace.")]


def _version(value: bool) -> None:
    if value:
        say(f"dat-runtime {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    pass


def _load(
    path: Path | None,
    sets: list[str] | None,
    extra: dict[str, Any],
    plan: Path | None = None,
) -> config.Config:
    overrides = list(sets or [])
    overrides += [f"{k}={v}" for k, v in extra.items() if v is not None]
    return config.load(path, overrides, plan)


def _allow(flag: bool) -> str | None:
    """``--allow-inadmissible`` as a config override: the run's processes and its recorded
    config then see it too."""
    return "true" if flag else None


def _text(value: str | None) -> str | None:
    """A string option as a TOML override value."""
    return None if value is None else f'"{value}"'


def _fmt(value: float | None, digits: int = 6) -> str:
    if value is None or value != value:  # None or NaN
        return "n/a"
    return f"{value:.{digits}g}"


def _stage_counts(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--stages {text!r}: expected comma-separated integers") from None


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
    counts = _stage_counts(stages)
    cfg = _load(config_path, sets, {"algorithm.allow_inadmissible": _allow(allow_inadmissible)})
    tables = theory_app.tabulate(config.resolve(cfg), counts)
    params, th = tables.params, tables.theory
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
    t.add_row("r̄*, ‖r̃*‖", f"{_fmt(tables.r_star_mean)}, {_fmt(tables.r_tilde_norm)}")
    out_console.print(t)
    for problem in tables.violations:
        say(f"warning: {problem}", err=True, style="yellow")
    s = Table(title="Stationary tracking error per stage count n")
    s.add_column("n", justify="right")
    s.add_column("bound (α/β)^n ‖r̃*‖", justify="right")
    s.add_column("lem4 ‖r̄*1 − x^{n,*}‖", justify="right")
    s.add_column("lem4 x^{n,*}")
    for row in tables.rows:
        x_n = row.last_stage
        shown = ", ".join(_fmt(v, 5) for v in x_n[:8]) + (" …" if len(x_n) > 8 else "")
        s.add_row(str(row.n), _fmt(row.bound), _fmt(row.lemma4_error), shown)
    out_console.print(s)


@app.command(cls=_RerunCommand)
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
    all_stages: AllStagesOpt = False,
    engine: Annotated[
        str | None,
        typer.Option(help="numba | numpy | auto (numba when it imports).", show_default=False),
    ] = None,
    out: OutOpt = None,
    overwrite: OverwriteOpt = False,
    rerun: RerunOpt = "off",
    allow_inadmissible: AllowOpt = False,
) -> None:
    """Run the vectorised simulator; print the summary and write a results directory.

    ``--rerun`` streams trial 0 to the dashboard (its stages too with ``--all-stages``).
    """
    # lazy: the simulator's SciPy and numba load only for the command that simulates
    from dat_runtime.app import simulate as simulate_app

    cfg = _load(
        config_path,
        sets,
        {
            "simulate.trials": trials,
            "run.steps": steps,
            "run.seed": seed,
            "algorithm.stages": stages,
            "simulate.mode": _text(mode),
            "simulate.engine": _text(engine),
            "algorithm.allow_inadmissible": _allow(allow_inadmissible),
        },
    )
    simulate_app.simulate(
        cfg,
        config.resolve(cfg),
        out=out,
        overwrite=overwrite,
        all_stages=all_stages,
        rerun=rerun,
        report=_Terminal(),
    )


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


def _network(s: Any, mode: str | None) -> Network:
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
    ids: Annotated[
        str | None,
        typer.Option(
            "--ids",
            help="Several agents in this process, on one Zenoh session: 0-249, 0,4,7-9, or "
            "hostname:K (the StatefulSet ordinal p hosts agents p·K … p·K+K−1).",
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
    on_signals(die_with_parent=announce)
    try:
        s = _settings(ctx, settings.AgentSettings)
        if s.ids is not None and s.id is not None:
            raise ConfigError("give --id (one agent) or --ids (several), not both")
        cfg = _load(s.config, list(s.sets), {})
        params = config.resolve(cfg, allow_inadmissible=s.allow_inadmissible)
        hosted = () if s.ids is None else pool_ids(s.ids, params.n_agents)
        agent_id = hosted[0] if hosted else s.agent_id()
        plan = AgentPlan(
            agent_app.agent_spec(cfg),
            params,
            agent_id,
            _network(s, s.zenoh_mode),
            announce=announce,
            wait_go=wait_go,
            expect_monitor=s.expect_monitor,
            heartbeat=s.heartbeat,
            heartbeat_s=s.heartbeat_s,
            rejoin=s.rejoin,
            agent_ids=hosted,
        )
    except Stopped:
        sys.exit(143)
    exec_agent(plan)  # validated: the agent itself runs in a lean process (same PID)


@app.command(cls=_RerunCommand)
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
    on_signals(die_with_parent=announce)
    s = _settings(ctx, settings.MonitorSettings)
    cfg = _load(s.config, list(s.sets), {})
    params = config.resolve(cfg, allow_inadmissible=s.allow_inadmissible)
    target = parse_target(s.rerun)
    out = monitor_app.prepare_out(s.out, overwrite=s.overwrite, resume=s.resume)
    asm, complete = Monitor(
        cfg,
        params,
        _network(s, s.zenoh_mode),
        out,
        announce=announce,
        idle_timeout_s=s.idle_timeout,
        all_stages=s.all_stages,
        progress=_LiveLine(cfg.run.steps),
        dashboard=None if target.kind == "off" else MonitorFeed(target, cfg),
        resume=s.resume,
        heartbeat=s.heartbeat,
        heartbeat_s=s.heartbeat_s,
    ).run()
    if not complete:
        say(
            f"monitor: incomplete run, {asm.missing()} (step, agent) records missing "
            f"({asm.missing_ranges()})",
            err=True,
        )
    say(f"monitor: results written to {out}/", err=True)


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
    where = path or os.environ.get("DAT_HEARTBEAT")
    if not where:
        raise ConfigError("health: no heartbeat file: give PATH or set DAT_HEARTBEAT")
    state = check(where)
    if state.healthy:
        say(f"healthy: {state.message}")
    else:
        say(f"unhealthy: {state.message}", err=True)
        raise typer.Exit(1)


@app.command(cls=_RerunCommand)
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
    all_stages: AllStagesOpt = False,
    out: OutOpt = None,
    overwrite: OverwriteOpt = False,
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
    faults: Annotated[
        Path | None,
        typer.Option(
            "--faults",
            help=f"Fault plan to carry out: a TOML file of {escape('[[faults]]')} tables (and any "
            "config sections it needs), laid over the config (docs/faults.md).",
            show_default=False,
        ),
    ] = None,
    router: Annotated[
        bool,
        typer.Option(
            "--router", help="Start a router too; every process is its client (no direct links)."
        ),
    ] = False,
    agents_per_process: Annotated[
        str | None,
        typer.Option(
            help="K | auto: up to K agents per process on one Zenoh session (auto: one process "
            "per core); runtime.agents_per_process.",
            show_default=False,
        ),
    ] = None,
    allow_inadmissible: AllowOpt = False,
) -> None:
    """Start N agent processes and the monitor on this host, run, stop them, print the summary."""
    cfg = _load(
        config_path,
        sets,
        {
            "run.steps": steps,
            "run.seed": seed,
            "algorithm.stages": stages,
            "runtime.clock": _text(clock),
            "runtime.period_ms": period_ms,
            "runtime.agents_per_process": _text(agents_per_process)
            if agents_per_process == "auto"
            else agents_per_process,
            "algorithm.allow_inadmissible": _allow(allow_inadmissible),
        },
        faults,
    )
    try:
        run_app.run(
            cfg,
            config.resolve(cfg),
            out=out,
            overwrite=overwrite,
            all_stages=all_stages,
            rerun=rerun,
            connect=connect,
            security_dir=security_dir,
            restart=restart,
            max_restarts=max_restarts,
            report=_Terminal(),
            router=router,
        )
    except Stopped as why:
        say(f"stopped ({why}); every agent and the monitor were shut down", err=True)
        sys.exit(130)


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
    # lazy: cryptography loads only for the command that writes certificates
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
    say(
        f"wrote {len(written)} files to {out.resolve()}/: start the router with "
        f"`dat-runtime router --zenoh-config {out}/router.json5`, then "
        f"`dat-runtime run --security-dir {out}` (or each process with its own "
        f"--zenoh-config); keep ca-key.pem offline"
    )


@app.command()
def sweep(
    config_path: ConfigArg = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,… (TOML values); the points are the product.",
            show_default=False,
        ),
    ] = None,
    sets: SetOpt = None,
    trials: Annotated[int | None, typer.Option(help="Monte Carlo trials M per point.")] = None,
    steps: Annotated[int | None, typer.Option(help="Steps T.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random draw.")] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            help="A Dask scheduler, tcp://HOST:8786 (default: a LocalCluster here).",
            show_default=False,
        ),
    ] = None,
    trials_per_task: Annotated[
        int | None, typer.Option(help="Split each point's trials into tasks of this many.")
    ] = None,
    out: Annotated[Path, typer.Option(help="Sweep directory (resumed if it exists).")] = Path(
        "results/sweep"
    ),
    allow_inadmissible: AllowOpt = False,
) -> None:
    """Run a grid of simulations on Dask: DIR/sweep.parquet and DIR/points/<hash>/ (resumable)."""
    finished: list[sweeps.Point] = []
    try:
        outcome = sweeps.run(config_path, grid or [], sets=sets or [], trials=trials, steps=steps,
                             seed=seed, scheduler=scheduler, trials_per_task=trials_per_task,
                             out=out, allow_inadmissible=allow_inadmissible, progress=True,
                             on_point=finished.append)  # fmt: skip
    except KeyboardInterrupt:
        say(f"interrupted: {len(finished)} more points finished and kept in {out}; the same "
            "command resumes the sweep")  # fmt: skip
        raise
    _print_sweep(outcome)


@app.command()
def plot(
    dirs: Annotated[
        list[Path], typer.Argument(help="Results directories (simulate or run), or one sweep.")
    ],
    out: Annotated[Path, typer.Option(help="Directory for the PNG figures.")] = Path("figures"),
) -> None:
    """PNG figures after the paper's Figs. 6-4 (naive), 6-5 (error) and 6-6 (error against δ);
    for a sweep directory, each swept parameter against the final error."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    sweep_dir = len(dirs) == 1 and is_sweep(dirs[0])
    for path in plot_sweep(dirs[0], out) if sweep_dir else make_plots(list(dirs), out):
        say(f"wrote {path}")


def _print_sweep(outcome: sweeps.SweepOutcome) -> None:
    """The sweep's table: per point its grid values, status and final figures; then the refused
    points' reasons and the counts."""
    table, keys = outcome.table, list(outcome.keys)
    t = Table(title="sweep: the final figures of each point")
    for c in [*keys, "status", "‖E[x^n − r̄ 1]‖", "± SE", "bound", "lem4"]:
        t.add_column(c, justify="right")
    for _, row in table.iterrows():
        figures = [row["error_of_mean"], row["error_of_mean_se"], row["bound"], row["lemma4_error"]]
        t.add_row(*[str(row[k]) for k in keys], str(row["status"]), *(_fmt(v, 4) for v in figures))
    out_console.print(t)
    for _, row in table[table["status"] == "refused"].iterrows():
        say(f"refused {', '.join(f'{k}={row[k]}' for k in keys)}: {row['reason']}")
    say(f"{len(table)} points ({outcome.ran} run, {outcome.resumed} resumed, {outcome.refused} "
        f"refused); sweep written to {outcome.out / sweeps.SWEEP_FILE}")  # fmt: skip


def _print_summary(summary: Summary) -> None:
    """The final figures; for a networked run also its network totals, the monitor's restarts
    and the agents' faults."""
    final, params = summary.final, summary.params
    t = Table(
        title=f"{summary.mode}: N={params.n_agents}, n={params.stages}, τ={params.tau}, "
        f"M={summary.trials} trials, T={summary.steps} steps ({summary.elapsed_s:.2f} s)"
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
    if summary.trials == 1:
        say(
            "one trial: the expectation of eq3-5 is that run's own error, noise included; "
            "`dat-runtime simulate --trials M` estimates it (and its standard error) over M runs"
        )
    say(f"results written to {summary.out}/ (summary.json, trace.parquet)")
    net = summary.network
    if net is not None:
        say(
            f"network: injected drops {net.injected_drops}, lost {net.lost}, late {net.late}, "
            f"invalid {net.invalid}; missing telemetry {net.missing_telemetry}"
        )
    if summary.monitor_restarts:
        rec = summary.recovery
        say(
            f"monitor: restarted {summary.monitor_restarts} time(s); (step, agent) records "
            f"replayed from its journal {rec.get('records_from_journal')}, recovered from the "
            f"agents' telemetry caches {rec.get('records_recovered')}"
        )
    _print_faults(summary.faults)


def _print_faults(faults: dict | None) -> None:
    """The launcher's fault summary: the fault plan's faults injected, agent processes that
    failed, restarts, rejoins."""
    if not faults:
        return
    for rec in faults.get("injected", []):
        say(_injected_line(rec))
    for rec in faults.get("not_injected", []):
        say(f"fault {rec['fault']} ({rec['kind']}): not injected: {rec['reason']}")
    if not faults["agent_failures"]:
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


def _injected_line(rec: dict) -> str:
    """One fault of the plan as carried out, and what was observed of it."""
    who = f" agent {rec['agent']}" if "agent" in rec else ""
    head = (
        f"fault {rec['fault']} ({rec['kind']}{who}): at step {rec['injected_at_step']}, "
        f"{rec['injected_at_s']:.2f} s"
    )
    if "skipped" in rec or "error" in rec:
        return f"{head}: {rec.get('skipped') or rec.get('error')}"
    obs = rec["observed"]
    waited = max(obs["neighbours_waited_s"].values(), default=0.0)
    error = next((v for k, v in obs.items() if k.startswith("error_at_")), None)
    under = obs.get("steps_until_under_bound")
    return (
        f"{head}; neighbours waited up to {waited:.2f} s, lost {obs['messages_lost']}, "
        f"error then {_fmt(error, 3)}, "
        + (
            "not under the bound by the end"
            if under is None
            else f"under the bound {under} steps on"
        )
    )


def _is(err: BaseException, name: str) -> bool:
    """Whether ``err`` is click's exception class ``name`` (typer may bundle its own click, so
    the class is matched by name, as typer itself does)."""
    return any(c.__name__ == name for c in type(err).__mro__)


def usage_line(err: Exception) -> str:
    """A click usage error as ``<field>: <reason>``: the option or argument and what is wrong,
    then where the command's help is."""
    ctx = getattr(err, "ctx", None)
    where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
    param = getattr(err, "param", None)
    if _is(err, "BadParameter") and param is not None:
        field = param.opts[0] if param.param_type_name == "option" else param.human_readable_name
        reason = "missing" if _is(err, "MissingParameter") else err.message
        return f"{field}: {reason}{where}"
    if _is(err, "NoSuchOption"):
        maybe = err.possibilities
        hint = f"; did you mean {' or '.join(sorted(maybe))}?" if maybe else ""
        return f"{err.option_name}: No such option{hint}{where}"
    command = ctx.info_name if ctx is not None else "dat-runtime"
    return f"{command}: {err.format_message()}{where}"


def main() -> None:
    """Entry point: every usage error and every error of ours prints one line and exits 2."""
    try:
        code = app(standalone_mode=False)
    except DatError as err:
        sys.stderr.write(f"error: {err}\n")
        sys.exit(2)
    except ModuleNotFoundError as err:  # a package of an extra this install does not have
        sys.stderr.write(f"error: {err.msg}\n")
        sys.exit(2)
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)
    except Exception as err:
        if _is(err, "NoArgsIsHelpError"):  # the help has been printed
            sys.exit(2)
        if not _is(err, "UsageError"):
            raise
        sys.stderr.write(f"error: {usage_line(err)}\n")
        sys.exit(2)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
