"""A Rerun sink for the tracking error traces: used by ``simulate`` and by the monitor of ``run``.

Entities (timeline ``step``; every series has an explicit colour, one per agent)::

    tracking/error_norm     ‖r̄(k) 1 − x^n(k)‖            (the paper's Fig. 6-6, blue)
    tracking/delta          δ(k) = (α/β)^n ‖r̃(k)‖         (Fig. 6-6, red)
    tracking/lemma4         ‖r̄* 1 − x^{n,*}‖ of lem4, a constant reference line
    error/agent_<i>         x_i^n(k) − r̄(k)                (Fig. 6-5)
    agents/<i>/r, r_hat, x  r_i(k), r̂_i(k), x_i^n(k)
    stages                  all stages as an n × N tensor per logged step (readable at n = 100)
    network/graph           the graph
    network/links/<i>-<j>/injected_drops, lost, delivery_rate
                            per link, both directions: drops injected by the shim, messages lost
                            by the network, the observed delivery rate (also as text by the graph)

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

import numpy as np
from numpy.typing import NDArray

from dat_runtime.core.params import Params
from dat_runtime.errors import ConfigError

__all__ = ["Target", "parse_target", "RerunSink", "agent_colors", "read_scalars"]

APP_ID = "dat-runtime"
FLUSH_S = 5.0  # the longest a closing sink waits for a reachable viewer to take the data


@dataclass(frozen=True)
class Target:
    kind: str  # off | save | connect | serve | spawn
    arg: str = ""  # the file, the URL or host[:port]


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


def read_scalars(path: str | os.PathLike) -> dict[str, tuple[NDArray[np.int64], NDArray]]:
    """Every scalar series of an .rrd file: entity path -> (steps, values), sorted by step."""
    from rerun.chunk import RrdReader

    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names or "step" not in names:
            continue
        steps = batch.column("step").to_numpy()
        values = np.array([v[0] for v in batch.column("Scalars:scalars").to_pylist()])
        parts.setdefault(str(chunk.entity_path), []).append((steps, values))
    out = {}
    for entity, chunks in parts.items():
        steps = np.concatenate([c[0] for c in chunks]).astype(np.int64)
        values = np.concatenate([c[1] for c in chunks])
        order = np.argsort(steps, kind="stable")
        out[entity] = (steps[order], values[order])
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RerunSink:
    """Streams the run's traces to a Rerun recording."""

    def __init__(
        self,
        params: Params,
        ratio_n: float,
        lemma4_error: float,
        target: Target,
        *,
        recording_id: str | None = None,
        stage_every: int = 1,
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
        self._ratio_n = ratio_n
        self._lemma4 = lemma4_error
        self._stage_every = max(1, stage_every)
        self._range = (np.inf, -np.inf)
        self._viewer: subprocess.Popen | None = None
        self.url = ""
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self._open(target)
        n_agents = params.n_agents
        colors = agent_colors(n_agents)
        self._colors = colors
        static = [
            ("tracking/error_norm", "‖r̄ 1 − xⁿ‖", [40, 90, 220]),
            ("tracking/delta", "δ(k) = (α/β)ⁿ ‖r̃(k)‖", [220, 40, 40]),
            ("tracking/lemma4", "lem4: ‖r̄* 1 − x^{n,*}‖", [120, 120, 120]),
        ]
        for path, name, color in static:
            self.rec.log(
                path, rr.SeriesLines(names=[name], colors=[color], widths=[2.0]), static=True
            )
        for i in range(n_agents):
            c = colors[i].tolist()
            self.rec.log(
                f"error/agent_{i}", rr.SeriesLines(names=[f"agent {i}"], colors=[c]), static=True
            )
            for what, width in (("r", 1.0), ("r_hat", 1.0), ("x", 2.0)):
                self.rec.log(
                    f"agents/{i}/{what}",
                    rr.SeriesLines(names=[f"{what} {i}"], colors=[c], widths=[width]),
                    static=True,
                )
        self._log_graph()
        blueprint = rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="/tracking", name="error and bound (Fig. 6-6)"),
                    rrb.TimeSeriesView(origin="/error", name="tracking error per agent (Fig. 6-5)"),
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="/agents", name="r, r̂ and xⁿ per agent"),
                    rrb.TensorView(origin="/stages", name="all stages (stage × agent)"),
                    rrb.Vertical(
                        rrb.GraphView(origin="/network/graph", name="the graph"),
                        rrb.TextLogView(origin="/network/graph/links", name="link delivery"),
                    ),
                    rrb.TimeSeriesView(origin="/network/links", name="drops and delivery per link"),
                ),
            ),
            collapse_panels=True,
        )
        self.rec.send_blueprint(blueprint, make_active=True)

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
        idx = [rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64))]
        r_bar = r.mean(axis=1, keepdims=True)
        err = x_n - r_bar

        def col(path: str, values: NDArray[np.float64]) -> None:
            self.rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))

        col("tracking/error_norm", np.linalg.norm(err, axis=1))
        col("tracking/delta", self._ratio_n * np.linalg.norm(r - r_bar, axis=1))
        col("tracking/lemma4", np.full(len(steps), self._lemma4))
        for i in range(self.params.n_agents):
            col(f"error/agent_{i}", err[:, i])
            col(f"agents/{i}/r", r[:, i])
            col(f"agents/{i}/r_hat", r_hat[:, i])
            col(f"agents/{i}/x", x_n[:, i])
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
            for k, m in enumerate(steps):
                if m % self._stage_every == 0:
                    x = stages[k].T
                    self.rec.set_time("step", sequence=int(m))
                    self.rec.log(
                        "stages",
                        rr.Tensor(
                            x,
                            dim_names=["stage", "agent"],
                            value_range=(lo, hi if hi > lo else lo + 1),
                        ),
                    )

    def log_network(
        self,
        step: int,
        link_counters: dict[tuple[int, int], NDArray[np.int64]],
        link_delivery: NDArray[np.float64],
    ) -> None:
        """Per link at ``step``: cumulative drops injected by the shim and lost by the network
        (both directions), and the observed delivery rate, also as a line next to the graph."""
        rr = self._rr
        self.rec.set_time("step", sequence=int(step))
        for (i, j), rate in zip(self.params.edges.tolist(), link_delivery, strict=True):
            both = link_counters[(i, j)] + link_counters[(j, i)]
            self.rec.log(f"network/links/{i}-{j}/injected_drops", rr.Scalars(float(both[1])))
            self.rec.log(f"network/links/{i}-{j}/lost", rr.Scalars(float(both[2])))
            self.rec.log(f"network/links/{i}-{j}/delivery_rate", rr.Scalars(float(rate)))
        labels = [
            f"{i}–{j}: {d:.0%}"
            for (i, j), d in zip(self.params.edges.tolist(), link_delivery, strict=True)
        ]
        self.rec.log("network/graph/links", rr.TextLog("link delivery " + "; ".join(labels)))

    def _log_graph(self) -> None:
        """The graph (static: it does not change during a run)."""
        rr = self._rr
        nodes = [str(i) for i in range(self.params.n_agents)]
        self.rec.log(
            "network/graph", rr.GraphNodes(nodes, labels=nodes, colors=self._colors), static=True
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
