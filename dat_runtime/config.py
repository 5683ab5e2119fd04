"""Configuration: pydantic models loaded from TOML, ``--set`` overrides, and resolution to Params.

This is the one place defaults live.  The embedded default is the paper's example
(``dat_runtime/configs/paper_example.toml``).  Every error becomes a :class:`ConfigError` whose
message names the field and the reason.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import warnings
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dat_runtime.core import graph as graphs
from dat_runtime.core.params import Mode, Params
from dat_runtime.core.reference import Exponential, Schedule, Window
from dat_runtime.errors import ConfigError

__all__ = [
    "DEFAULT_CONFIG_NAME",
    "Config",
    "FaultConfig",
    "check_faults",
    "apply_overrides",
    "overlay",
    "read_plan",
    "set_dotted",
    "load",
    "load_default",
    "resolve",
    "telemetry_cache_batches",
]

DEFAULT_CONFIG_NAME = "paper_example.toml"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# ---------------------------------------------------------------------------------------- graph
class PathGraph(_Model):
    kind: Literal["path"]
    agents: int = Field(ge=2)


class RingGraph(_Model):
    kind: Literal["ring"]
    agents: int = Field(ge=3)


class StarGraph(_Model):
    kind: Literal["star"]
    agents: int = Field(ge=2)


class CompleteGraph(_Model):
    kind: Literal["complete"]
    agents: int = Field(ge=2)


class GridGraph(_Model):
    kind: Literal["grid"]
    rows: int = Field(ge=1)
    cols: int = Field(ge=1)


class ErdosRenyiGraph(_Model):
    kind: Literal["erdos-renyi"]
    agents: int = Field(ge=2)
    prob: float = Field(gt=0, le=1)
    seed: int = Field(0, ge=0)


class GeometricGraph(_Model):
    kind: Literal["geometric"]
    agents: int = Field(ge=2)
    radius: float = Field(gt=0)
    seed: int = Field(0, ge=0)


class EdgeListGraph(_Model):
    kind: Literal["edges"]
    agents: int = Field(ge=2)
    edges: list[tuple[int, int]] = Field(min_length=1)


GraphConfig = Annotated[
    PathGraph
    | RingGraph
    | StarGraph
    | CompleteGraph
    | GridGraph
    | ErdosRenyiGraph
    | GeometricGraph
    | EdgeListGraph,
    Field(discriminator="kind"),
]


# ------------------------------------------------------------------------------ other sections
Probability = Annotated[float, Field(ge=0, lt=1)]


class BurstConfig(_Model):
    """Gilbert–Elliott bursty loss on the neighbour channels, on top of θ (beyond the paper)."""

    p_good_to_bad: Probability
    p_bad_to_good: float = Field(gt=0, le=1)
    loss_good: float = Field(0.0, ge=0, le=1)
    loss_bad: float = Field(1.0, ge=0, le=1)


class NetworkConfig(_Model):
    drop_prob: Probability | list[Probability] = 0.0
    """p_ij (eq3-2): one value for every link, or one per edge in the graph's edge order."""
    drop_model: Literal["per-link", "per-direction"] = "per-link"
    latency: int = Field(0, ge=0)
    """Extra neighbour latency d in steps (beyond the paper: a prediction published at step m is
    used at step m + d).  The fault shim injects it and the simulator models it."""
    burst: BurstConfig | None = None
    """Gilbert–Elliott loss on top of θ (beyond the paper), one chain per stream of θ."""


class AlgorithmConfig(_Model):
    tau: int = Field(5, ge=0)
    stages: int = Field(10, ge=1)
    epsilon: float = 0.125
    alpha: float = 0.5
    k_x: float = 0.5
    k_r: float = 0.5
    allow_inadmissible: bool = False
    """Run gains outside the ranges of lem4 / theor:conv (for experiments)."""


class ZeroInput(_Model):
    kind: Literal["zero"]


class WindowInput(_Model):
    kind: Literal["window"]
    value: float
    start: int = Field(ge=0)
    stop: int = Field(ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> WindowInput:
        if self.stop < self.start:
            raise ValueError("stop must be >= start")
        return self


class ExponentialInput(_Model):
    kind: Literal["exponential"]
    amplitude: float
    rate: float = Field(ge=0, lt=1)
    start: int = Field(0, ge=0)


class Segment(_Model):
    start: int = Field(ge=0)
    stop: int = Field(ge=0)
    value: float


class PiecewiseInput(_Model):
    kind: Literal["piecewise"]
    segments: list[Segment] = Field(min_length=1)


InputConfig = Annotated[
    ZeroInput | WindowInput | ExponentialInput | PiecewiseInput, Field(discriminator="kind")
]

PerAgent = float | list[float]


class UniformSpread(_Model):
    """Per-agent values drawn once, uniformly in [low, high), from an explicit seed."""

    kind: Literal["uniform"]
    low: float
    high: float
    seed: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _ordered(self) -> UniformSpread:
        if self.high < self.low:
            raise ValueError("high must be >= low")
        return self

    def draw(self, n: int) -> np.ndarray:
        return np.random.default_rng(self.seed).uniform(self.low, self.high, n)


class ReferenceConfig(_Model):
    """eq3-4.  Every value is one number for all agents or a list with one per agent."""

    initial: PerAgent | UniformSpread = 0.0
    h: PerAgent = 1.0
    phi: PerAgent = 0.01
    psi: PerAgent = 1.0
    input: InputConfig | list[InputConfig] = ZeroInput(kind="zero")


class InitConfig(_Model):
    """Initial values; x and x_hat may also be a list of per-agent lists (one value per stage)."""

    x: PerAgent | list[list[float]] = 0.0
    x_hat: PerAgent | list[list[float]] = 0.0
    r_hat: PerAgent = 0.0
    p: PerAgent = 1.0
    r_pred: PerAgent = 0.0


class RunConfig(_Model):
    steps: int = Field(1000, ge=1)
    seed: int = Field(0, ge=0)


class RuntimeConfig(_Model):
    """The networked runtime (``run``, ``agent``, ``monitor``)."""

    run: str = "dat"
    """Run name: every key is under dat/<run>/."""
    clock: Literal["lockstep", "realtime"] = "lockstep"
    period_ms: float = Field(20.0, gt=0)
    """Realtime step period."""
    collect_fraction: float = Field(0.8, gt=0, le=1)
    """Realtime: neighbours' messages must be in by this fraction of the period."""
    timeout_s: float = Field(10.0, gt=0)
    """Lockstep: a live neighbour silent for this long counts as lost for the step."""
    restart_wait_s: float | None = Field(None, ge=0)
    """Lockstep: a neighbour that vanished (its process ended) before the end of the run is still
    waited for this long, once, as a supervisor may restart it; meanwhile the rest of the network
    holds, so the restarted agent rejoins a run that is still together.  The wait of one step is
    also bounded by ``timeout_s`` from the start of its collect: a hold longer than ten seconds
    raises both.  None: ``timeout_s`` under ``run --restart on-failure``, else 0 (a vanished
    neighbour is given up on at once)."""
    ready_timeout_s: float = Field(60.0, gt=0)
    """How long an agent waits for its neighbours (and the monitor) before starting."""
    sensor: Literal["simulated", "external"] = "simulated"
    """external: z_i is read from dat/<run>/agent/<i>/measurement."""
    lease_ms: int = Field(3000, ge=100)
    """Zenoh session lease: a hung process counts as gone after this (too short a lease makes
    busy processes look gone: 1 s was not enough for 32 agents on 2 cores)."""
    telemetry_every: int | None = Field(None, ge=1)
    """Steps per telemetry message to the monitor.  Default (see :func:`telemetry_batch`): 50 in
    lockstep, where a batch is a few tens of milliseconds of a run and the monitor's work per step
    is half what it is with batches of 10; in realtime the steps of about 0.2 s (10 at the default
    20 ms period), so the live view lags little."""
    monitor_outage_s: float = Field(30.0, gt=0)
    """How long the monitor may be gone (crashed, restarting) without losing telemetry: an agent
    that has done its steps waits this long for the monitor's receipt before it exits, and a
    realtime agent's telemetry cache covers this long by default."""
    telemetry_cache: int | None = Field(None, ge=1)
    """Telemetry batches each agent keeps for a monitor that comes back (a bounded cache; older
    batches are dropped first).  Default: the whole run in lockstep, ``monitor_outage_s`` worth
    of batches in realtime (at most the whole run)."""
    journal_dir: str | None = None
    """Each agent appends every step it completes to ``agent-<i>.journal`` in this directory, which
    outlives a killed process; a restarted agent hands its predecessor's unsent steps over to the
    monitor.  None: the results directory under ``run``, no journal for an agent started on its
    own; "": no journal."""
    start_at: float | None = None
    """Realtime: the common start time (Unix seconds) of agents started on their own; ``run``
    sets it for the agents it starts."""
    agents_per_process: Annotated[int, Field(ge=1)] | Literal["auto"] = 1
    """``run``: agents hosted by one process on one Zenoh session (docs/scaling.md); the N agents
    are cut into slices of consecutive ids, at most this many each.  ``auto``: one process per
    core of this host."""
    kalman: Literal["filterpy", "numpy"] = "numpy"
    """The agent process's Kalman filter: eq4-4 in numpy (the default; tests hold it equal to
    filterpy's KalmanFilter to 1e-12), or filterpy's KalmanFilter itself, whose import loads SciPy
    and more than doubles an agent's memory (about 50 → 120 MB resident)."""


class SimulateConfig(_Model):
    trials: int = Field(100, ge=1)
    mode: Mode = Mode.FULL
    # numba: the compiled, fused step; numpy: array operations; auto: numba when it imports
    engine: Literal["auto", "numba", "numpy"] = "auto"


# ------------------------------------------------------------------------------------- faults
class _Fault(_Model):
    """When a fault of the plan is carried out: at a step of the run or at a time (seconds after
    the run's common start), exactly one of the two."""

    at_step: int | None = Field(None, ge=0)
    at_s: float | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _one_time(self) -> _Fault:
        if (self.at_step is None) == (self.at_s is None):
            raise ValueError("give at_step or at_s (exactly one)")
        return self


class KillAgent(_Fault):
    """SIGKILL agent ``agent``'s process (a supervisor restarts it: ``run --restart``)."""

    kind: Literal["kill-agent"]
    agent: int = Field(ge=0)


class StopAgent(_Fault):
    """SIGSTOP agent ``agent``'s process, SIGCONT it ``for_s`` seconds later."""

    kind: Literal["stop-agent"]
    agent: int = Field(ge=0)
    for_s: float = Field(gt=0)


class KillMonitor(_Fault):
    """SIGKILL the monitor (the launcher starts it again with ``--resume``)."""

    kind: Literal["kill-monitor"]


class RestartRouter(_Fault):
    """SIGKILL the run's router and start it again on the same port ``down_s`` seconds later."""

    kind: Literal["restart-router"]
    down_s: float = Field(0.0, ge=0)


class CutAgent(_Fault):
    """Cut agent ``agent`` off the network for ``for_s`` seconds: ``run --router`` stalls the
    relay its one link, to the router, goes through (:mod:`dat_runtime.runtime.relay`)."""

    kind: Literal["cut-agent"]
    agent: int = Field(ge=0)
    for_s: float = Field(gt=0)


FaultConfig = Annotated[
    KillAgent | StopAgent | KillMonitor | RestartRouter | CutAgent,
    Field(discriminator="kind"),
]


class DashboardConfig(_Model):
    """The Rerun dashboard (docs/design.md, "The dashboard at scale")."""

    aggregate_above: int = Field(64, ge=1)
    """Past this many agents the dashboard logs aggregates (percentile bands, the worst agents,
    a downsampled heat map) instead of entities per agent and per link."""
    worst: int = Field(5, ge=1)
    """How many of the worst agents (largest |x_i^n − r̄|) the aggregate view names."""
    heat_columns: int = Field(100, ge=1)
    """The aggregate heat map's columns: each the mean of a block of consecutive agents."""


class Config(_Model):
    graph: GraphConfig = PathGraph(kind="path", agents=4)
    network: NetworkConfig = NetworkConfig()
    algorithm: AlgorithmConfig = AlgorithmConfig()
    reference: ReferenceConfig = ReferenceConfig()
    init: InitConfig = InitConfig()
    run: RunConfig = RunConfig()
    simulate: SimulateConfig = SimulateConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    dashboard: DashboardConfig = DashboardConfig()
    faults: list[FaultConfig] = []
    """The fault plan ``run`` carries out (docs/faults.md)."""

    @model_validator(mode="after")
    def _faults_in_the_run(self) -> Config:
        # ConfigError, not ValueError: pydantic passes it on as it is, its message names the field
        last = self.run.steps - 1
        for i, f in enumerate(self.faults):
            if f.at_step is not None and f.at_step > last:
                raise ConfigError(
                    f"faults[{i}].at_step: {f.at_step} is past the run's last step {last} "
                    f"(run.steps = {self.run.steps})"
                )
            if f.at_s is not None and self.runtime.clock == "realtime":
                length = self.run.steps * self.runtime.period_ms / 1000.0
                if f.at_s >= length:
                    raise ConfigError(
                        f"faults[{i}].at_s: {f.at_s:g} s is past the end of the run "
                        f"({self.run.steps} steps of {self.runtime.period_ms:g} ms = {length:g} s)"
                    )
        return self


# ------------------------------------------------------------------------------------- loading
_UNION_TAGS = {
    "path",
    "ring",
    "star",
    "complete",
    "grid",
    "geometric",
    "edges",
    "zero",
    "window",
    "exponential",
    "piecewise",
}


def _format_error(err: ValidationError) -> str:
    # a union reports one error per branch: prefer the branch whose type matched and failed later
    wrong_type = ("_type", "_parsing", "union_tag_invalid", "literal_error")
    errors = err.errors()
    first = min(errors, key=lambda e: (e["type"].endswith(wrong_type), -len(e["loc"])))
    # keep field names and list indices; drop pydantic's union-branch labels ("constrained-float")
    # and the tag of a tagged union ("graph.path.agents" -> "graph.agents")
    parts: list[str] = []
    prev: object = None
    for p in first["loc"]:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        elif str(p).isidentifier() and not (prev in ("graph", "input") and p in _UNION_TAGS):
            parts.append(f".{p}")
        prev = p
    loc = "".join(parts).lstrip(".") or "config"
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    return f"{loc}: {msg}"


# keys that moved: old dotted key -> new one (the old one still works, with a warning)
MOVED_KEYS = {"runtime.latency": "network.latency", "runtime.burst": "network.burst"}


def _move_old_keys(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with every key of :data:`MOVED_KEYS` under its new name (a FutureWarning each);
    a ConfigError when both the old and the new name are given."""
    moved = None
    for old, new in MOVED_KEYS.items():
        (old_sec, old_key), (new_sec, new_key) = old.split("."), new.split(".")
        section = data.get(old_sec)
        if not isinstance(section, dict) or old_key not in section:
            continue
        if moved is None:
            moved = _deepcopy(data)
        target = moved.setdefault(new_sec, {})
        if not isinstance(target, dict):
            continue  # the validation names the malformed section
        if new_key in target:
            raise ConfigError(f"{old}: moved to {new}, which is also given; keep only {new}")
        target[new_key] = moved[old_sec].pop(old_key)
        warnings.warn(f"{old} is deprecated: use {new}", FutureWarning, stacklevel=3)
    return data if moved is None else moved


def from_dict(data: dict[str, Any]) -> Config:
    data = _move_old_keys(data)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(err)) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML config file (``.json`` files, as the launcher writes them, are read as JSON)."""
    path = Path(path)
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            with path.open("rb") as f:
                data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: invalid JSON: {err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read: {err.strerror}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table of sections")
    return data


def default_dict() -> dict[str, Any]:
    """The embedded paper example, as a raw dict."""
    text = resources.files("dat_runtime").joinpath("configs", DEFAULT_CONFIG_NAME).read_text()
    return tomllib.loads(text)


def load_default() -> Config:
    return from_dict(default_dict())


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: keep it as a string (e.g. drop_model=per-direction)


_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")


def parse_value(text: str) -> Any:
    """A TOML value, or a bare word (``per-direction``) as a string; anything else that is not
    TOML is refused (ConfigError), e.g. ``[0.1,`` or ``0.1.2``."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.fullmatch(text):
            return text
        raise ConfigError(f"{text!r} does not parse as a TOML value") from None


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides (values in TOML syntax) to a raw config dict."""
    data = _deepcopy(data)
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        set_dotted(data, key, _parse_value(value.strip()), option="--set")
    return data


def set_dotted(data: dict[str, Any], key: str, value: Any, *, option: str) -> None:
    """Set ``dotted.key`` of a raw config dict to ``value``, making the tables on the way; a key
    through a value that is not a table is refused, naming ``option`` (``--set``, ``--grid``)."""
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{option} {key}: {part} is not a table")
        node = child
    node[parts[-1]] = value


def _deepcopy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _deepcopy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deepcopy(v) for v in data]
    return data


def load(
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    plan: str | Path | None = None,
) -> Config:
    """Load ``path`` (or the embedded paper example), lay the fault plan file ``plan`` over it
    (:func:`read_plan`) and apply ``--set`` overrides."""
    data = default_dict() if path is None else read_toml(path)
    if plan is not None:
        data = overlay(data, read_plan(plan))
    return from_dict(apply_overrides(data, overrides or []))


def read_plan(path: str | Path) -> dict[str, Any]:
    """A fault plan file (``run --faults``): its ``[[faults]]`` tables, and any other section
    of a config the plan needs (``[run]``, ``[runtime]``: laid over the config)."""
    data = read_toml(path)
    if not isinstance(data.get("faults"), list) or not data["faults"]:
        raise ConfigError(f"{path}: a fault plan needs at least one [[faults]] table")
    return data


def overlay(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``top`` laid over it: tables merged key by key, any other value (a list of
    tables too) replaced."""
    merged = _deepcopy(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = overlay(merged[key], value)
        else:
            merged[key] = _deepcopy(value)
    return merged


def check_faults(cfg: Config, n_agents: int) -> None:
    """ConfigError unless every fault of the plan names an agent of the graph (0..N-1)."""
    for i, f in enumerate(cfg.faults):
        agent = getattr(f, "agent", None)
        if agent is not None and agent >= n_agents:
            raise ConfigError(
                f"faults[{i}].agent: {agent} is not an agent of the graph "
                f"(agents 0..{n_agents - 1})"
            )


# ----------------------------------------------------------------------------------- resolving
def build_edges(g: GraphConfig) -> tuple[int, np.ndarray]:
    """(N, edges) of a graph section; raises ConfigError if the graph is not connected."""
    try:
        match g:
            case PathGraph():
                n, e = g.agents, graphs.path(g.agents)
            case RingGraph():
                n, e = g.agents, graphs.ring(g.agents)
            case StarGraph():
                n, e = g.agents, graphs.star(g.agents)
            case CompleteGraph():
                n, e = g.agents, graphs.complete(g.agents)
            case GridGraph():
                n, e = g.rows * g.cols, graphs.grid(g.rows, g.cols)
            case ErdosRenyiGraph():
                n, e = g.agents, graphs.erdos_renyi(g.agents, g.prob, g.seed)
            case GeometricGraph():
                n, e = g.agents, graphs.geometric(g.agents, g.radius, g.seed)
            case EdgeListGraph():
                n, e = g.agents, graphs.normalise_edges(g.edges, g.agents)
    except ValueError as err:
        raise ConfigError(f"graph.edges: {err}") from None
    if n < 2:
        raise ConfigError("graph: at least 2 agents are needed")
    if not graphs.is_connected(e, n):
        raise ConfigError(
            f"graph: the {g.kind} graph is disconnected (the paper assumes connected)"
        )
    return n, e


def _per_agent(value: float | list[float], n: int, field: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(
            f"{field}: expected one number or a list of {n} (one per agent), got {len(value)}"
        )
    return arr


def _per_agent_stage(value: Any, n: int, stages: int, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except ValueError:
        raise ConfigError(
            f"{field}: lists of per-agent stage values must all have {stages} entries"
        ) from None
    if arr.ndim == 0:
        return np.full((n, stages), float(arr))
    if arr.shape == (n,):
        return np.repeat(arr[:, None], stages, axis=1)
    if arr.shape == (n, stages):
        return arr
    raise ConfigError(
        f"{field}: expected a number, {n} numbers (one per agent) or {n} lists of {stages} "
        f"(one per agent and stage), got shape {arr.shape}"
    )


def _schedule(cfg: InputConfig) -> Schedule:
    match cfg:
        case ZeroInput():
            return Schedule()
        case WindowInput():
            return Schedule((Window(cfg.value, cfg.start, cfg.stop),))
        case ExponentialInput():
            return Schedule((Exponential(cfg.amplitude, cfg.rate, cfg.start),))
        case PiecewiseInput():
            return Schedule(tuple(Window(s.value, s.start, s.stop) for s in cfg.segments))
    raise AssertionError(cfg)


def _burst(b: BurstConfig) -> tuple[float, float, float, float]:
    return (b.p_good_to_bad, b.p_bad_to_good, b.loss_good, b.loss_bad)


def resolve(cfg: Config, *, allow_inadmissible: bool = False) -> Params:
    """Validate the whole configuration against itself and build the core's Params."""
    n, edges = build_edges(cfg.graph)
    check_faults(cfg, n)
    net, alg, ref, ini = cfg.network, cfg.algorithm, cfg.reference, cfg.init
    if isinstance(net.drop_prob, list):
        if len(net.drop_prob) != len(edges):
            raise ConfigError(
                f"network.drop_prob: expected one number or a list of {len(edges)} "
                f"(one per edge), got {len(net.drop_prob)}"
            )
        drop = np.asarray(net.drop_prob, dtype=np.float64)
    else:
        drop = np.full(len(edges), float(net.drop_prob))
    h = _per_agent(ref.h, n, "reference.h")
    phi = _per_agent(ref.phi, n, "reference.phi")
    psi = _per_agent(ref.psi, n, "reference.psi")
    if np.any(h <= 0):
        raise ConfigError("reference.h: the measurement gain must be > 0")
    if np.any(phi < 0):
        raise ConfigError("reference.phi: a variance cannot be negative")
    if np.any(psi <= 0):
        raise ConfigError(
            "reference.psi: the measurement noise variance must be > 0 (Assumption ass2(ii))"
        )
    inputs = ref.input if isinstance(ref.input, list) else [ref.input] * n
    if len(inputs) != n:
        raise ConfigError(
            f"reference.input: expected one schedule or a list of {n}, got {len(inputs)}"
        )
    p0 = _per_agent(ini.p, n, "init.p")
    if np.any(p0 < 0):
        raise ConfigError("init.p: a mean-squared error cannot be negative")
    params = Params(
        n_agents=n,
        edges=edges,
        drop_prob=drop,
        drop_model=net.drop_model,
        tau=alg.tau,
        stages=alg.stages,
        eps=alg.epsilon,
        alpha=alg.alpha,
        k_x=alg.k_x,
        k_r=alg.k_r,
        h=h,
        phi=phi,
        psi=psi,
        r0=ref.initial.draw(n)
        if isinstance(ref.initial, UniformSpread)
        else _per_agent(ref.initial, n, "reference.initial"),
        inputs=tuple(_schedule(s) for s in inputs),
        x0=_per_agent_stage(ini.x, n, alg.stages, "init.x"),
        x_hat0=_per_agent_stage(ini.x_hat, n, alg.stages, "init.x_hat"),
        r_hat0=_per_agent(ini.r_hat, n, "init.r_hat"),
        p0=p0,
        r_pred0=_per_agent(ini.r_pred, n, "init.r_pred"),
        latency=net.latency,
        burst=None if net.burst is None else _burst(net.burst),
    )
    if not (allow_inadmissible or alg.allow_inadmissible):
        from dat_runtime.core import theory

        problems = theory.admissibility_violations(params)
        if problems:
            raise ConfigError(
                problems[0] + " (set algorithm.allow_inadmissible = true or pass "
                "--allow-inadmissible to run it anyway)"
            )
    return params


def telemetry_batch(cfg: Config) -> int:
    """Steps per telemetry message (``runtime.telemetry_every``, or its default: see
    :class:`RuntimeConfig`)."""
    rt = cfg.runtime
    if rt.telemetry_every is not None:
        return rt.telemetry_every
    if rt.clock == "realtime":
        return max(1, round(200.0 / rt.period_ms))
    return 50


def telemetry_cache_batches(cfg: Config) -> int:
    """How many telemetry batches an agent keeps for a restarted monitor (``runtime.
    telemetry_cache``, or its default: see :class:`RuntimeConfig`)."""
    rt = cfg.runtime
    every = telemetry_batch(cfg)
    whole_run = -(-cfg.run.steps // every)
    if rt.telemetry_cache is not None:
        return rt.telemetry_cache
    if rt.clock == "realtime":
        steps = math.ceil(rt.monitor_outage_s * 1000.0 / rt.period_ms)
        return min(whole_run, -(-steps // every) + 1)
    return whole_run
