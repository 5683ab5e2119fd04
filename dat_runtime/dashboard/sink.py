"""A Rerun sink for the tracking error traces: used by ``simulate`` and by the monitor of ``run``.

Entities (timeline ``step``; every series has an explicit colour, one per agent), up to
``dashboard.aggregate_above`` agents (64 by default)::

    tracking/error_norm     ‖r̄(k) 1 − x^n(k)‖            (the paper's Fig. 6-6, blue)
    tracking/delta          δ(k) = (α/β)^n ‖r̃(k)‖         (Fig. 6-6, red)
    tracking/lemma4         ‖r̄* 1 − x^{n,*}‖ of lem4, a constant reference line
    error/agent_<i>         x_i^n(k) − r̄(k)                (Fig. 6-5)
    agents/<i>/r, r_hat, x  r_i(k), r̂_i(k), x_i^n(k)
    stages                  all stages as an n × N tensor per logged step (readable at n = 100)
    network/graph           the graph, each node at its position (static)
    network/graph/links     the delivery rate of every link, as a line of text
    network/delivery/<i>-<j>             per link, both directions: the observed delivery rate
    network/drops/<i>-<j>/injected, lost the drops injected by the shim, the messages lost by
                                         the network (cumulative)

Past ``aggregate_above`` agents, a number of entities that does not grow with N (Rerun's viewer
slows down at about a thousand entities): the ``tracking/`` series as above, and, each one entity
with one series per band (min, p5, p50, p95, max over the agents or links at each step,
:mod:`dat_runtime.dashboard.aggregate`)::

    error/bands             of x_i^n(k) − r̄(k)
    error/worst             the |error| of the ``dashboard.worst`` agents of largest |error|
    error/worst_agents      those agents by name, a line of text per step
    agents/r, r_hat, x      of r_i(k), r̂_i(k), x_i^n(k)
    stages                  n × B, B = ``dashboard.heat_columns`` blocks of consecutive agents,
                            each block's mean
    network/graph           as above, without labels
    network/graph/links     the delivery rate's bands and the links of lowest delivery
    network/delivery, network/drops/injected, network/drops/lost    of the per-link series above

A view shows the entities under its origin (Rerun's query expressions have no other wildcard than
a trailing ``/**``), so each view has its own subtree.

Series go out in column batches (``send_columns``), so logging costs little per step.  Targets:
``save`` writes an .rrd file, ``connect`` streams to a running viewer (gRPC URL), ``serve``
starts ``rerun --serve-web`` bound to a host (127.0.0.1 by default) and streams to it, ``spawn``
opens the desktop viewer (refused with a clear message when there is no display).  Before it
starts a viewer this module runs ``rerun analytics disable`` (Rerun's only opt-out, a setting in
the user's Rerun config), so no usage data is sent.
"""

from __future__ import annotations

import colorsys
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dat_runtime.config import DashboardConfig
from dat_runtime.core.params import Params
from dat_runtime.dashboard import aggregate
from dat_runtime.errors import ConfigError

__all__ = [
    "Target",
    "View",
    "BAND_COLORS",
    "parse_target",
    "RerunSink",
    "agent_colors",
    "read_components",
    "read_scalars",
    "read_views",
]

APP_ID = "dat-runtime"
FLUSH_S = 5.0  # the longest a closing sink waits for a reachable viewer to take the data


@dataclass(frozen=True)
class Target:
    kind: str  # off | save | connect | serve | spawn
    arg: str = ""  # the file, the URL or host[:port]


@dataclass(frozen=True)
class View:
    """One view of the dashboard's blueprint: ``kind`` (series, tensor, graph, text) draws the
    entities under ``origin``."""

    kind: str
    origin: str
    name: str


def _band_colors(rgb: tuple[int, int, int]) -> list[list[int]]:
    """The :data:`aggregate.BANDS` of one metric: min and max faint, p5 and p95 light, p50 full."""
    c = np.array(rgb, dtype=float)
    return [(c + (255 - c) * f).astype(int).tolist() for f in (0.7, 0.35, 0.0, 0.35, 0.7)]


BAND_COLORS = {
    "error": _band_colors((200, 50, 170)),
    "r": _band_colors((240, 150, 0)),
    "r_hat": _band_colors((140, 70, 210)),
    "x": _band_colors((20, 160, 60)),
    "delivery": _band_colors((0, 160, 170)),
    "injected drops": _band_colors((200, 30, 30)),
    "lost": _band_colors((110, 80, 40)),
}
"""Per aggregate metric, the colours of its :data:`aggregate.BANDS` (p50 full, the rest lighter)."""


def parse_target(text: str | None) -> Target:
    """``off``, ``save FILE.rrd``, ``connect URL``, ``serve [HOST[:PORT]]`` or ``spawn``."""
    if not text or text.strip() == "off":
        return Target("off")
    kind, _, arg = text.strip().partition(" ")
    arg = arg.strip()
    if kind == "save" and arg.endswith(".rrd"):
        folder = os.path.dirname(os.path.abspath(arg))
        if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            raise ConfigError(f"--rerun {text!r}: cannot write into {folder}")
        return Target("save", arg)
    if kind == "connect" and re.fullmatch(r"rerun(\+https?)?://[^\s/]+(/\S*)?", arg):
        return Target("connect", arg)
    if kind == "serve":
        host, _, port = (arg or "127.0.0.1").partition(":")
        if not host or (port and not (port.isdigit() and 0 < int(port) < 65536)):
            raise ConfigError(f"--rerun {text!r}: expected serve HOST[:PORT]")
        return Target("serve", arg or "127.0.0.1")
    if kind == "spawn" and not arg:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError(
                "--rerun spawn: no display here (DISPLAY is not set); use 'serve' and open "
                "the printed URL in a browser, or 'save FILE.rrd'"
            )
        return Target("spawn")
    raise ConfigError(
        f"--rerun {text!r}: expected off, 'save FILE.rrd', 'connect rerun+http://HOST:PORT/proxy', "
        "'serve [HOST[:PORT]]' or spawn"
    )


def agent_colors(n_agents: int) -> NDArray[np.uint8]:
    """One distinct RGB colour per agent (evenly spaced hues)."""
    rgb = [colorsys.hsv_to_rgb(i / max(n_agents, 1), 0.75, 0.9) for i in range(n_agents)]
    return (np.array(rgb) * 255).astype(np.uint8)


def _rerun_cli() -> str:
    """The ``rerun`` executable of this environment, with usage analytics switched off."""
    # the binary itself, not the `rerun` wrapper script, so that stopping it stops the viewer
    try:
        import rerun_cli

        exe = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    except ImportError:
        exe = ""
    if not os.path.exists(exe):
        exe = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    subprocess.run([exe, "analytics", "disable"], capture_output=True, timeout=30, check=False)
    return exe


def read_components(
    path: str | os.PathLike,
) -> dict[str, dict[str, tuple[NDArray[np.int64] | None, list]]]:
    """Every component of an .rrd file's recording: entity path -> component (``Scalars:scalars``,
    ``TextLog:text``, ...) -> (steps, the rows' values), sorted by step; steps None for static
    data."""
    from rerun.chunk import RrdReader

    parts: dict[str, dict[str, list[tuple[np.ndarray | None, list]]]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        steps = batch.column("step").to_numpy() if "step" in names else None
        for name in names:
            if ":" in name:
                rows = batch.column(name).to_pylist()
                parts.setdefault(str(chunk.entity_path), {}).setdefault(name, []).append(
                    (steps, rows)
                )
    out: dict[str, dict[str, tuple[NDArray[np.int64] | None, list]]] = {}
    for entity, comps in parts.items():
        for name, chunks in comps.items():
            rows = [row for _, rs in chunks for row in rs]
            if any(st is None for st, _ in chunks):
                out.setdefault(entity, {})[name] = (None, rows)
                continue
            steps = np.concatenate([st for st, _ in chunks]).astype(np.int64)
            order = np.argsort(steps, kind="stable")
            out.setdefault(entity, {})[name] = (steps[order], [rows[k] for k in order])
    return out


def read_scalars(path: str | os.PathLike) -> dict[str, tuple[NDArray[np.int64], NDArray]]:
    """Every scalar series of an .rrd file: entity path -> (steps, values), sorted by step;
    values (K,) for one series, (K, S) for an entity of S series."""
    out = {}
    for entity, comps in read_components(path).items():
        if "Scalars:scalars" not in comps or comps["Scalars:scalars"][0] is None:
            continue
        steps, rows = comps["Scalars:scalars"]
        values = np.array(rows, dtype=float)
        out[entity] = (steps, values[:, 0] if values.shape[1] == 1 else values)
    return out


def read_views(path: str | os.PathLike) -> list[dict[str, object]]:
    """The views of an .rrd file's blueprint: class (``TimeSeries``, ``TextLog``, ``Tensor``,
    ``Graph``), name, origin and the query expressions of its contents."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    fields: dict[str, dict[str, list]] = {}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            entity = str(chunk.entity_path)
            if not entity.startswith("/view/"):
                continue
            view = "/".join(entity.split("/")[:3])
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name:
                    fields.setdefault(view, {})[name] = batch.column(name).to_pylist()[-1]
    return [
        {
            "class": f["ViewBlueprint:class_identifier"][0],
            "name": f["ViewBlueprint:display_name"][0],
            "origin": f["ViewBlueprint:space_origin"][0],
            "contents": f.get("ViewContents:query", ["$origin/**"]),
            **{k: v for k, v in f.items() if not k.startswith(("ViewBlueprint:", "ViewContents"))},
        }
        for f in fields.values()
        if "ViewBlueprint:class_identifier" in f
    ]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RerunSink:
    """Streams the run's traces to a Rerun recording.

    Up to ``dashboard.aggregate_above`` agents it logs entities per agent and per link (the
    module's docstring); past it, aggregates whose number does not grow with N (:data:`AGGREGATE`).
    ``positions``: where the graph view draws each agent (:func:`aggregate.layout`)."""

    def __init__(
        self,
        params: Params,
        ratio_n: float,
        lemma4_error: float,
        target: Target,
        *,
        recording_id: str | None = None,
        stage_every: int = 1,
        dashboard: DashboardConfig | None = None,
        positions: NDArray[np.float64] | None = None,
    ) -> None:
        try:
            import rerun as rr
            import rerun.blueprint as rrb
        except ImportError:
            raise ConfigError(
                "--rerun: the dashboard needs rerun-sdk (pip install 'dat-runtime[dashboard]'; "
                "in containers, the full image)"
            ) from None

        self._rr = rr
        self.params = params
        self.dashboard = dashboard or DashboardConfig()
        self.aggregate = params.n_agents > self.dashboard.aggregate_above
        self._ratio_n = ratio_n
        self._lemma4 = lemma4_error
        self._stage_every = max(1, stage_every)
        self._range = (np.inf, -np.inf)
        self._viewer: subprocess.Popen | None = None
        self.url = ""
        self.positions = (
            positions if positions is not None else aggregate.layout(None, params)
        ).astype(float)
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self._open(target)
        self._colors = agent_colors(params.n_agents)
        static = [
            ("tracking/error_norm", "‖r̄ 1 − xⁿ‖", [40, 90, 220]),
            ("tracking/delta", "δ(k) = (α/β)ⁿ ‖r̃(k)‖", [220, 40, 40]),
            ("tracking/lemma4", "lem4: ‖r̄* 1 − x^{n,*}‖", [120, 120, 120]),
        ]
        for path, name, color in static:
            self.rec.log(
                path, rr.SeriesLines(names=[name], colors=[color], widths=[2.0]), static=True
            )
        if self.aggregate:
            self._log_aggregate_styles()
        else:
            self._log_agent_styles()
        self._log_graph()
        self.views = self._views()
        self.rec.send_blueprint(self._blueprint(rrb), make_active=True)

    def _log_agent_styles(self) -> None:
        rr = self._rr
        for i in range(self.params.n_agents):
            c = self._colors[i].tolist()
            self.rec.log(
                f"error/agent_{i}", rr.SeriesLines(names=[f"agent {i}"], colors=[c]), static=True
            )
            for what, width in (("r", 1.0), ("r_hat", 1.0), ("x", 2.0)):
                self.rec.log(
                    f"agents/{i}/{what}",
                    rr.SeriesLines(names=[f"{what} {i}"], colors=[c], widths=[width]),
                    static=True,
                )
        for i, j in self.params.edges.tolist():
            self.rec.log(
                f"network/delivery/{i}-{j}", rr.SeriesLines(names=[f"{i}–{j}"]), static=True
            )
            for what in ("injected", "lost"):
                self.rec.log(
                    f"network/drops/{i}-{j}/{what}",
                    rr.SeriesLines(names=[f"{i}–{j} {what}"]),
                    static=True,
                )

    def _log_aggregate_styles(self) -> None:
        rr = self._rr
        k = min(self.dashboard.worst, self.params.n_agents)
        widths = [1.0, 1.0, 2.5, 1.0, 1.0]
        for path, what in (
            ("error/bands", "error"),
            ("agents/r", "r"),
            ("agents/r_hat", "r_hat"),
            ("agents/x", "x"),
            ("network/delivery", "delivery"),
            ("network/drops/injected", "injected drops"),
            ("network/drops/lost", "lost"),
        ):
            self.rec.log(
                path,
                rr.SeriesLines(
                    names=[f"{what} {b}" for b in aggregate.BANDS],
                    colors=BAND_COLORS[what],
                    widths=widths,
                ),
                static=True,
            )
        self.rec.log(
            "error/worst",
            rr.SeriesLines(
                names=[f"|error| worst {r + 1}" for r in range(k)],
                colors=agent_colors(k).tolist(),
                widths=[1.0] * k,
            ),
            static=True,
        )

    def _views(self) -> list[View]:
        """The blueprint's views: what each draws and from where (tests read them back)."""
        per = "per agent" if not self.aggregate else "over agents: min, p5, p50, p95, max"
        views = [
            View("series", "/tracking", "error and bound (Fig. 6-6)"),
            View("series", "/error", f"tracking error {per} (Fig. 6-5)"),
            View("series", "/agents", f"r, r̂ and xⁿ {per}"),
            View("tensor", "/stages", "all stages (stage × agent)"),
            View("graph", "/network/graph", "the graph"),
            View("text", "/network/graph/links", "link delivery"),
            View("series", "/network/delivery", "delivery rate per link"),
            View("series", "/network/drops", "drops per link (injected, lost)"),
        ]
        if self.aggregate:
            blocks = len(aggregate.block_bounds(self.params.n_agents, self.dashboard.heat_columns))
            views[3] = View("tensor", "/stages", f"all stages (stage × {blocks - 1} agent blocks)")
            views.insert(3, View("text", "/error/worst_agents", "the worst agents"))
        return views

    def _blueprint(self, rrb: Any) -> Any:
        """The layout of :attr:`views`: the two figures of the paper on top; below, the per agent
        series, the heat map (above the worst agents), the graph (above the link delivery), the
        two link plots."""

        def make(v: View) -> Any:
            if v.kind == "tensor":  # stretched over the panel: n × N is wider than tall
                return rrb.TensorView(origin=v.origin, name=v.name, view_fit="Fill")
            if v.kind == "text":
                return rrb.TextLogView(origin=v.origin, name=v.name)
            if v.kind == "graph":
                lo, hi = self.positions.min(axis=0), self.positions.max(axis=0)
                pad = 0.08 * max(float((hi - lo).max()), 1.0)
                return rrb.GraphView(
                    origin=v.origin,
                    name=v.name,
                    visual_bounds=rrb.VisualBounds2D(
                        x_range=[lo[0] - pad, hi[0] + pad], y_range=[lo[1] - pad, hi[1] + pad]
                    ),
                    # the nodes stay where they are logged: no force moves them
                    force_link=rrb.archetypes.ForceLink(enabled=False),
                    force_many_body=rrb.archetypes.ForceManyBody(enabled=False),
                    force_position=rrb.archetypes.ForcePosition(enabled=False),
                    force_collision_radius=rrb.archetypes.ForceCollisionRadius(enabled=False),
                    force_center=rrb.archetypes.ForceCenter(enabled=False),
                )
            return rrb.TimeSeriesView(origin=v.origin, name=v.name)

        def of(kind: str, origin: str = "") -> list[Any]:
            return [
                make(v)
                for v in self.views
                if v.kind == kind and (not origin or v.origin.startswith(origin))
            ]

        tracking, error, agents = (make(v) for v in self.views[:3])
        (tensor,) = of("tensor")
        (graph,) = of("graph")
        texts = {v.origin: make(v) for v in self.views if v.kind == "text"}
        link_text = texts.pop("/network/graph/links")
        return rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(tracking, error),
                rrb.Horizontal(
                    agents,
                    rrb.Vertical(tensor, *texts.values(), row_shares=[2] + [1] * len(texts)),
                    rrb.Vertical(graph, link_text, row_shares=[3, 1]),
                    rrb.Vertical(*of("series", "/network")),
                ),
            ),
            collapse_panels=True,
        )

    # -- targets -------------------------------------------------------------------------------
    def _open(self, target: Target) -> None:
        try:
            self._open_target(target)
        except RuntimeError as err:  # rerun's own failures (file, endpoint)
            self.stop_viewer()
            raise ConfigError(f"--rerun {target.kind} {target.arg}: {err}") from None

    def _open_target(self, target: Target) -> None:
        rec = self.rec
        if target.kind == "save":
            rec.save(target.arg)
        elif target.kind == "connect":
            rec.connect_grpc(target.arg)
            self.url = target.arg
        elif target.kind == "serve":
            self.url = self._serve(target.arg)
        elif target.kind == "spawn":
            if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise ConfigError(
                    "--rerun spawn: no display here (DISPLAY is not set); use 'serve' and open "
                    "the printed URL in a browser, or 'save FILE.rrd'"
                )
            _rerun_cli()
            rec.spawn()
        else:
            raise ConfigError(f"rerun target {target.kind!r} cannot be opened")

    def _serve(self, where: str) -> str:
        """Start ``rerun --serve-web`` on ``host`` and stream to it; returns the viewer URL."""
        host, _, port = where.partition(":")
        web_port = int(port) if port else _free_port()
        grpc_port = _free_port()
        exe = _rerun_cli()
        env = dict(os.environ)
        self._viewer = subprocess.Popen(
            [
                exe,
                "--serve-web",
                "--bind",
                host,
                "--web-viewer-port",
                str(web_port),
                "--port",
                str(grpc_port),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        grpc = f"rerun+http://{host}:{grpc_port}/proxy"
        deadline = time.monotonic() + 20
        while True:
            try:
                with socket.create_connection((host, grpc_port), timeout=0.2):
                    break
            except OSError:
                if self._viewer.poll() is not None or time.monotonic() > deadline:
                    self.stop_viewer()
                    raise ConfigError(
                        f"--rerun serve: the viewer did not start on {host}"
                    ) from None
                time.sleep(0.1)
        self.rec.connect_grpc(grpc)
        return f"http://{host}:{web_port}/?url={grpc}"

    # -- data ----------------------------------------------------------------------------------
    def log_steps(
        self,
        steps: NDArray[np.int64],
        x_n: NDArray[np.float64],
        r: NDArray[np.float64],
        r_hat: NDArray[np.float64],
        stages: NDArray[np.float64] | None = None,
    ) -> None:
        """Log K consecutive steps: ``x_n``, ``r``, ``r_hat`` (K, N) and ``stages`` (K, N, n)."""
        rr = self._rr
        if len(steps) == 0:
            return
        steps = np.asarray(steps, dtype=np.int64)
        r_bar = r.mean(axis=1, keepdims=True)
        err = x_n - r_bar
        self._col("tracking/error_norm", steps, np.linalg.norm(err, axis=1))
        self._col("tracking/delta", steps, self._ratio_n * np.linalg.norm(r - r_bar, axis=1))
        self._col("tracking/lemma4", steps, np.full(len(steps), self._lemma4))
        if self.aggregate:
            self._log_aggregates(steps, err, x_n, r, r_hat)
        else:
            for i in range(self.params.n_agents):
                self._col(f"error/agent_{i}", steps, err[:, i])
                self._col(f"agents/{i}/r", steps, r[:, i])
                self._col(f"agents/{i}/r_hat", steps, r_hat[:, i])
                self._col(f"agents/{i}/x", steps, x_n[:, i])
        if stages is not None:
            # one colour scale: the span of the references and of the stages seen so far (NaN,
            # as an external sensor's unknown r, is left out)
            for v in (r, stages):
                finite = v[np.isfinite(v)]
                if finite.size:
                    self._range = (
                        min(self._range[0], float(finite.min())),
                        max(self._range[1], float(finite.max())),
                    )
            lo, hi = self._range
            dims = ["stage", "agent block" if self.aggregate else "agent"]
            for k, m in enumerate(steps):
                if m % self._stage_every == 0:
                    x = stages[k].T
                    if self.aggregate:
                        x = aggregate.heat_blocks(stages[k], self.dashboard.heat_columns)
                    self.rec.set_time("step", sequence=int(m))
                    self.rec.log(
                        "stages",
                        rr.Tensor(x, dim_names=dims, value_range=(lo, hi if hi > lo else lo + 1)),
                    )

    def _col(self, path: str, steps: NDArray[np.int64], values: NDArray[np.float64]) -> None:
        """One scalar series (values (K,)) or one multi-series entity (values (K, S))."""
        rr = self._rr
        self.rec.send_columns(
            path,
            indexes=[rr.TimeColumn("step", sequence=steps)],
            columns=rr.Scalars.columns(scalars=values),
        )

    def _log_aggregates(
        self,
        steps: NDArray[np.int64],
        err: NDArray[np.float64],
        x_n: NDArray[np.float64],
        r: NDArray[np.float64],
        r_hat: NDArray[np.float64],
    ) -> None:
        rr = self._rr
        self._col("error/bands", steps, aggregate.bands(err))
        for path, v in (("agents/r", r), ("agents/r_hat", r_hat), ("agents/x", x_n)):
            self._col(path, steps, aggregate.bands(v))
        ids = aggregate.worst(err, self.dashboard.worst)
        top = np.take_along_axis(err, ids, axis=1)
        self._col("error/worst", steps, np.abs(top))
        text = [
            f"worst {len(row)} at step {m}: "
            + ", ".join(f"agent {i} ({e:+.3g})" for i, e in zip(row, vals, strict=True))
            for m, row, vals in zip(steps.tolist(), ids.tolist(), top.tolist(), strict=True)
        ]
        self.rec.send_columns(
            "error/worst_agents",
            indexes=[rr.TimeColumn("step", sequence=steps)],
            columns=rr.TextLog.columns(text=text),
        )

    def log_network(
        self,
        step: int,
        link_counters: dict[tuple[int, int], NDArray[np.int64]],
        link_delivery: NDArray[np.float64],
    ) -> None:
        """Per link at ``step``: cumulative drops injected by the shim and lost by the network
        (both directions), and the observed delivery rate (the monitor's counters)."""
        both = np.array(
            [link_counters[(i, j)] + link_counters[(j, i)] for i, j in self.params.edges.tolist()]
        ).reshape(-1, 3)
        self.log_links(
            np.array([step]), both[None, :, 1], both[None, :, 2], np.asarray(link_delivery)[None]
        )

    def log_theta(self, theta: NDArray[np.bool_]) -> None:
        """The links of a simulation: ``theta`` (T, 2|E|) as :func:`dat_runtime.sim.link_deliveries`
        gives it; every drop is injected (none lost), the delivery rate is the share delivered
        so far of both directions."""
        n_edges = len(self.params.edges)
        steps = np.arange(len(theta))
        keep = (steps % self._stage_every == 0) | (steps == len(theta) - 1)
        delivered = np.cumsum(theta[:, :n_edges].astype(np.int64) + theta[:, n_edges:], axis=0)
        drops = 2 * (steps + 1)[:, None] - delivered
        self.log_links(
            steps[keep],
            drops[keep],
            np.zeros_like(drops[keep]),
            delivered[keep] / (2 * (steps[keep] + 1))[:, None],
        )

    def log_links(
        self,
        steps: NDArray[np.int64],
        injected_drops: NDArray[np.int64],
        lost: NDArray[np.int64],
        delivery: NDArray[np.float64],
    ) -> None:
        """K steps of every undirected link (edge order), arrays (K, |E|): cumulative drops
        injected and lost over both directions, and the delivery rate; and a text line of the
        delivery rates at the last step, by the graph."""
        rr = self._rr
        steps = np.asarray(steps, dtype=np.int64)
        edges = self.params.edges.tolist()
        if self.aggregate:
            self._col("network/drops/injected", steps, aggregate.bands(injected_drops))
            self._col("network/drops/lost", steps, aggregate.bands(lost))
            self._col("network/delivery", steps, aggregate.bands(delivery))
            order = np.argsort(delivery[-1], kind="stable")[: self.dashboard.worst]
            worst = ", ".join(f"{edges[e][0]}–{edges[e][1]}: {delivery[-1, e]:.0%}" for e in order)
            p = aggregate.bands(delivery[-1:])[0]
            text = (
                f"link delivery over {len(edges)} links: "
                + ", ".join(f"{b} {v:.0%}" for b, v in zip(aggregate.BANDS, p, strict=True))
                + f"; lowest {len(order)}: {worst}"
            )
        else:
            for e, (i, j) in enumerate(edges):
                self._col(f"network/drops/{i}-{j}/injected", steps, injected_drops[:, e])
                self._col(f"network/drops/{i}-{j}/lost", steps, lost[:, e])
                self._col(f"network/delivery/{i}-{j}", steps, delivery[:, e])
            text = "link delivery " + "; ".join(
                f"{i}–{j}: {d:.0%}" for (i, j), d in zip(edges, delivery[-1], strict=True)
            )
        self.rec.set_time("step", sequence=int(steps[-1]))
        self.rec.log("network/graph/links", rr.TextLog(text))

    def _log_graph(self) -> None:
        """The graph (static: it does not change during a run), each node where
        :attr:`positions` puts it, a third of the typical spacing across."""
        rr = self._rr
        n = self.params.n_agents
        nodes = [str(i) for i in range(n)]
        spread = float(np.ptp(self.positions, axis=0).max()) if n > 1 else aggregate.LAYOUT_SPAN
        radius = max(spread / np.sqrt(n) / 6, 1.0)
        self.rec.log(
            "network/graph",
            rr.GraphNodes(
                nodes,
                positions=self.positions,
                labels=nodes,
                colors=self._colors,
                show_labels=not self.aggregate,
                radii=np.full(n, radius),
            ),
            static=True,
        )
        edges = [(str(i), str(j)) for i, j in self.params.edges.tolist()]
        self.rec.log("network/graph", rr.GraphEdges(edges, graph_type="undirected"), static=True)

    def close(self) -> None:
        """Flush and disconnect; a viewer this sink started keeps running (serve).  Raises
        ConfigError if the data could not go.

        Bounded: a viewer that does not accept a TCP connection now gets no flush at all (its
        data is dropped), one that does gets at most ``FLUSH_S``; Rerun's disconnect then waits at
        most its own 5 s for a connection it is still attempting."""
        reachable = self._viewer_reachable()
        try:
            if not reachable:
                raise ConfigError(
                    f"--rerun: the viewer at {self.url} is not reachable; its dashboard data is "
                    "dropped (the results are written all the same)"
                )
            self.rec.flush(timeout_sec=FLUSH_S)
        except RuntimeError as err:
            raise ConfigError(f"--rerun: the dashboard data could not be sent: {err}") from None
        finally:
            try:
                self.rec.disconnect()
            except RuntimeError:
                pass

    def wait_viewer(self) -> None:
        """Block until the viewer this sink started (``serve``) exits; return at once if none."""
        if self._viewer is not None:
            self._viewer.wait()

    def _viewer_reachable(self) -> bool:
        """Whether the gRPC endpoint streamed to (connect, serve) accepts a TCP connection within
        a second; True for the other targets (a file, the spawned desktop viewer)."""
        url = self.url if "://" in self.url and "?url=" not in self.url else ""
        if "?url=" in self.url:  # serve: the web viewer's page carries the gRPC URL
            url = self.url.split("?url=", 1)[1]
        if not url:
            return True
        hostport = url.split("://", 1)[1].split("/", 1)[0]
        host, _, port = hostport.rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port or 9876)), timeout=1.0):
                return True
        except (OSError, ValueError):
            return False

    def stop_viewer(self) -> None:
        """Stop the viewer this sink started (``serve``), if any."""
        if self._viewer is not None and self._viewer.poll() is None:
            self._viewer.terminate()
            try:
                self._viewer.wait(10)
            except subprocess.TimeoutExpired:
                self._viewer.kill()
                self._viewer.wait()
