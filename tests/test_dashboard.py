"""The Rerun dashboard, checked by reading back what Rerun recorded."""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.dashboard.sink import parse_target, read_components, read_scalars, read_views
from dat_runtime.errors import ConfigError
from dat_runtime.sim import link_deliveries

from .helpers import children, cli, start, trace

RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _paper_ratio_n(stages: int) -> float:
    """(α/β)^n of the paper example in closed form: β = α + ε λ2(L̄), λ2 = 1 − cos(π/4)."""
    return (0.5 / (0.5 + 0.125 * (1 - np.cos(np.pi / 4)))) ** stages


def _paper_lemma4_error(stages: int) -> float:
    """‖r̄* 1 − x^{n,*}‖ of the paper example: x^{n,*} = (α A⁻¹)^n r*, A = α I + ε L_path / 2."""
    lap = np.diag([1.0, 2.0, 2.0, 1.0]) - np.diag([1.0] * 3, 1) - np.diag([1.0] * 3, -1)
    step = 0.5 * np.linalg.inv(0.5 * np.eye(4) + 0.125 * lap / 2)
    x_star = np.linalg.matrix_power(step, stages) @ np.array([2.0, 1.0, 5.0, 2.0])
    return float(np.linalg.norm(x_star - 2.5))


# what each kind of view draws: a view shows data when an entity it selects has this component
DRAWS = {
    "TimeSeries": "Scalars:scalars",
    "TextLog": "TextLog:text",
    "Tensor": "Tensor:data",
    "Graph": "GraphNodes:node_ids",
}


def _selects(expression: str, origin: str, entity: str) -> bool:
    """Rerun's query expressions: ``$origin`` substituted, a trailing ``/**`` the subtree (the
    entity itself and below), otherwise the one entity; Rerun has no other wildcard."""
    expr = expression.removeprefix("+").strip().replace("$origin", origin.rstrip("/"))
    if expr.endswith("/**"):
        base = expr[: -len("/**")]
        return entity == base or entity.startswith(base + "/")
    return entity == expr


def _check_views(rrd: Path, steps: int) -> dict[str, list[str]]:
    """Every view of the recording's blueprint selects entities holding the data it draws, on the
    ``step`` timeline up to the end of the run (static for the graph), and the graph view's
    bounds frame the nodes' positions.  Returns view name -> the entities it shows."""
    views, comps = read_views(rrd), read_components(rrd)
    assert {v["class"] for v in views} == set(DRAWS)
    shown = {}
    for v in views:
        for e in v["contents"]:
            assert not e.startswith("-") and "*" not in e.removesuffix("/**"), (v["name"], e)
        drawn = DRAWS[v["class"]]
        ents = [
            p
            for p, c in comps.items()
            if drawn in c and any(_selects(e, v["origin"], p) for e in v["contents"])
        ]
        assert ents, f"the view {v['name']!r} (origin {v['origin']}) has no data"
        for p in ents:
            at, rows = comps[p][drawn]
            assert rows, p
            if v["class"] == "Graph":
                assert at is None  # static
            else:
                # to the last step (a tensor: the monitor logs one every steps // 100)
                assert at is not None and at.max() >= steps - max(1, steps // 100), (v["name"], p)
            if v["class"] == "TimeSeries":
                # a series of every step, or (the links, whose counters the monitor has only as
                # totals) one point per monitor update at least
                assert len(at) >= (1 if p.startswith("/network/") else 2), p
                assert np.isfinite(np.array(rows, dtype=float)).all(), p
        shown[v["name"]] = ents
    (graph,) = [v for v in views if v["class"] == "Graph"]
    (entity,) = shown[graph["name"]]
    pos = np.array(comps[entity]["GraphNodes:positions"][1][0])
    ids = comps[entity]["GraphNodes:node_ids"][1][0]
    assert pos.shape == (len(ids), 2) and len(np.unique(pos, axis=0)) == len(ids)
    (bounds,) = graph["VisualBounds2D:range"]
    for axis, key in ((0, "x_range"), (1, "y_range")):
        lo, hi = bounds[key]
        assert lo <= pos[:, axis].min() and pos[:, axis].max() <= hi
    lo, hi = bounds["x_range"]
    assert np.ptp(pos[:, 0]) >= 0.8 * (hi - lo)  # the nodes fill the view across
    # and are not drawn as one blob: most nodes are further from their nearest one than a node
    # is wide
    radius = float(np.max(comps[entity]["GraphNodes:radii"][1][0]))
    gaps = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1) + np.diag(np.full(len(pos), np.inf))
    assert np.median(gaps.min(axis=1)) >= 2 * radius
    return shown


def _link_counts(params, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per undirected link (edge order), at each step: the cumulative drops over both directions
    and the share delivered so far, from the θ draws."""
    theta = link_deliveries(params, steps, seed)
    n_edges = len(params.edges)
    delivered = np.cumsum(theta[:, :n_edges] * 1 + theta[:, n_edges:], axis=0)
    sent = 2 * np.arange(1, steps + 1)[:, None]
    return sent - delivered, delivered / sent


def _check_recording(rrd: Path, out: Path, steps: int, n_agents: int = 4) -> None:
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    series = read_scalars(rrd)
    t = trace(out, trial=0)
    x = t["x"].reshape(steps, n_agents)
    r = t["r"].reshape(steps, n_agents)
    r_hat = t["r_hat"].reshape(steps, n_agents)
    err = x - r.mean(axis=1, keepdims=True)
    for i in range(n_agents):
        got_steps, got = series[f"/error/agent_{i}"]
        np.testing.assert_array_equal(got_steps, np.arange(steps))  # every step is there
        np.testing.assert_allclose(got, err[:, i], atol=1e-12, rtol=0)
        np.testing.assert_allclose(series[f"/agents/{i}/x"][1], x[:, i], atol=1e-12, rtol=0)
        np.testing.assert_allclose(series[f"/agents/{i}/r_hat"][1], r_hat[:, i], atol=1e-12, rtol=0)
    np.testing.assert_allclose(
        series["/tracking/error_norm"][1], np.linalg.norm(err, axis=1), atol=1e-12, rtol=0
    )
    # δ(k) = (α/β)^n ‖r(k) − r̄(k) 1‖ (n = 10) and Lemma 4's line, in closed form
    delta = _paper_ratio_n(10) * np.linalg.norm(r - r.mean(axis=1, keepdims=True), axis=1)
    np.testing.assert_allclose(series["/tracking/delta"][1], delta, atol=1e-12, rtol=0)
    np.testing.assert_allclose(
        series["/tracking/lemma4"][1], _paper_lemma4_error(10), atol=1e-12, rtol=0
    )
    shown = _check_views(rrd, steps)
    assert sorted(shown["delivery rate per link"]) == [
        f"/network/delivery/{i}-{i + 1}" for i in range(3)
    ]


def test_simulate_saves_a_recording_equal_to_the_results(tmp_path: Path) -> None:
    rrd, out = tmp_path / "sim.rrd", tmp_path / "sim"
    res = cli(
        "simulate",
        "--trials",
        "3",
        "--steps",
        "150",
        "--all-stages",
        "--out",
        str(out),
        "--rerun",
        f"save {rrd}",
    )
    assert res.returncode == 0, res.stderr
    _check_recording(rrd, out, 150)
    # the links' series are those of the θ draws of trial 0: every drop injected, none lost
    drops, share = _link_counts(config.resolve(config.load(None, [])), 150, seed=0)
    series = read_scalars(rrd)
    for e, (i, j) in enumerate(((0, 1), (1, 2), (2, 3))):
        steps, rate = series[f"/network/delivery/{i}-{j}"]
        np.testing.assert_array_equal(steps, np.arange(150))
        np.testing.assert_allclose(rate, share[:, e], atol=1e-12, rtol=0)
        np.testing.assert_array_equal(series[f"/network/drops/{i}-{j}/injected"][1], drops[:, e])
        np.testing.assert_array_equal(series[f"/network/drops/{i}-{j}/lost"][1], 0)


def test_run_saves_a_recording_equal_to_the_results(tmp_path: Path) -> None:
    rrd, out = tmp_path / "run.rrd", tmp_path / "run"
    res = cli("run", "--steps", "200", "--out", str(out), "--rerun", f"save {rrd}")
    assert res.returncode == 0, res.stderr
    _check_recording(rrd, out, 200)
    # per link: drops injected by the shim, lost by the network, observed delivery rate
    import json

    per_link = json.loads((out / "summary.json").read_text())["network"]["per_link"]
    assert len(per_link) == 6  # 3 links, both directions
    # the shim's drops are the simulator's θ draws (link_deliveries, which simulate shows)
    params = config.resolve(config.load(None, []))
    theta = link_deliveries(params, 200, seed=0)
    column = {(i, j): e for e, (i, j) in enumerate(params.edges.tolist())}
    column.update({(j, i): 3 + e for (i, j), e in list(column.items())})
    for link in per_link:
        assert link["delivered"] + link["injected_drops"] == 200 and link["lost"] == 0
        delivered = theta[:, column[(link["receiver"], link["sender"])]].sum()
        assert link["delivered"] == delivered
    _, share = _link_counts(params, 200, seed=0)
    series = read_scalars(rrd)
    for e, (i, j) in enumerate(((0, 1), (1, 2), (2, 3))):
        steps, rate = series[f"/network/delivery/{i}-{j}"]
        assert steps[-1] == 199 and rate[-1] == pytest.approx(share[-1, e], abs=1e-12)


@pytest.mark.parametrize("text", ["save out.txt", "connect", "spawn now", "loud"])
def test_bad_rerun_targets_are_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="--rerun"):
        parse_target(text)
    res = cli("simulate", "--steps", "5", "--trials", "1", "--rerun", text)
    assert res.returncode == 2 and res.stderr.startswith("error: --rerun")


def test_spawn_without_a_display_says_so(tmp_path: Path) -> None:
    res = cli(
        "simulate",
        "--steps",
        "5",
        "--trials",
        "1",
        "--out",
        str(tmp_path / "s"),
        "--rerun",
        "spawn",
        timeout=120,
        unset=("DISPLAY", "WAYLAND_DISPLAY"),
    )
    assert res.returncode == 2 and "no display here" in res.stderr


def test_serve_binds_loopback_prints_the_url_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    proc = start(
        "simulate",
        "--steps",
        "50",
        "--trials",
        "1",
        "--out",
        str(tmp_path / "s"),
        "--rerun",
        "serve 127.0.0.1",
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            m = re.search(r"serving (http://127\.0\.0\.1:\d+/\S*)", line)
            url = m.group(1) if m else None
        assert url, "no URL printed"
        with urllib.request.urlopen(url.split("?")[0], timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        viewer = _descendants(proc.pid)
        assert any("--serve-web" in _cmdline(pid) for pid in viewer), viewer
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    # the viewer the run started is stopped and reaped before the run exits
    assert [pid for pid in viewer if Path(f"/proc/{pid}").exists()] == []


def _descendants(pid: int) -> list[int]:
    """The PIDs of ``pid``'s children, theirs, and so on."""
    out = []
    for child in children(pid):
        out += [child, *_descendants(child)]
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_plot_writes_the_paper_figures(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The figures' lines are the series the trace gives: each agent's error in trial 0, and the
    norms over the trials with δ(k) and Lemma 4's level in closed form."""
    import matplotlib.figure
    import matplotlib.image

    from dat_runtime.dashboard.plots import plot

    naive, full = tmp_path / "naive", tmp_path / "full"
    assert (
        cli(
            "simulate", "--trials", "4", "--steps", "200", "--mode", "naive", "--out", str(naive)
        ).returncode
        == 0
    )
    assert cli("simulate", "--trials", "4", "--steps", "200", "--out", str(full)).returncode == 0
    figs = tmp_path / "figs"
    res = cli("plot", str(naive), str(full), "--out", str(figs))
    assert res.returncode == 0, res.stderr
    for name in ("fig6-4.png", "fig6-5.png", "fig6-6.png"):
        path = figs / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert matplotlib.image.imread(path).shape[:2] == (352, 880)  # 8 × 3.2 in at 110 dpi

    drawn: dict[str, list[np.ndarray]] = {}  # figure name -> y data of its lines
    save = matplotlib.figure.Figure.savefig

    def keep(fig, fname, *args, **kwargs):
        drawn[Path(fname).name] = [line.get_ydata() for ax in fig.axes for line in ax.lines]
        return save(fig, fname, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    plot([naive, full], tmp_path / "again")
    assert sorted(drawn) == ["fig6-4.png", "fig6-5.png", "fig6-6.png"]

    def arrays(out: Path) -> tuple[np.ndarray, np.ndarray]:
        t = trace(out)
        return t["x"].reshape(4, 200, 4), t["r"].reshape(4, 200, 4)  # (trial, step, agent)

    for name, out in (("fig6-4.png", naive), ("fig6-5.png", full)):
        x, r = arrays(out)
        err = x[0] - r[0].mean(axis=1, keepdims=True)
        assert len(drawn[name]) == 4
        for i, y in enumerate(drawn[name]):
            np.testing.assert_allclose(y, err[:, i], atol=1e-12, rtol=0)
    x, r = arrays(full)
    gap = x - r.mean(axis=2, keepdims=True)
    norm_mean, mean_norm, delta, lemma4 = drawn["fig6-6.png"]
    np.testing.assert_allclose(norm_mean, np.linalg.norm(gap.mean(axis=0), axis=1), atol=1e-12)
    np.testing.assert_allclose(mean_norm, np.linalg.norm(gap, axis=2).mean(axis=0), atol=1e-12)
    spread = np.linalg.norm(r - r.mean(axis=2, keepdims=True), axis=2).mean(axis=0)
    np.testing.assert_allclose(delta, _paper_ratio_n(10) * spread, atol=1e-12, rtol=0)
    np.testing.assert_allclose(lemma4, _paper_lemma4_error(10), atol=1e-12, rtol=0)
    res = cli("plot", str(tmp_path / "nothing"), "--out", str(figs))
    assert res.returncode == 2 and "not a results directory" in res.stderr


def _percentile(v: np.ndarray, q: float) -> float:
    """The q-th percentile of v by linear interpolation between the order statistics (numpy's
    default), written out."""
    s = np.sort(v)
    pos = q / 100 * (len(s) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (pos - lo) * (s[hi] - s[lo]))


def _bands(values: np.ndarray) -> np.ndarray:
    """(K, N) -> (K, 5): min, p5, p50, p95, max of each row."""
    return np.array([[_percentile(row, q) for q in (0, 5, 50, 95, 100)] for row in values])


def _worst_named(rows: list) -> list[list[int]]:
    """The agent ids a worst-agents text line names, in order."""
    return [[int(i) for i in re.findall(r"agent (\d+) \(", row[0])] for row in rows]


def _check_aggregates(
    rrd: Path, out: Path, steps: int, n_agents: int, worst: int, blocks: list[range]
) -> None:
    """The aggregate recording against the trace: the bands, the worst agents by name and their
    errors, the heat map's block means."""
    t = trace(out, trial=0)
    x, r, r_hat = (t[c].reshape(steps, n_agents) for c in ("x", "r", "r_hat"))
    err = x - r.mean(axis=1, keepdims=True)
    series = read_scalars(rrd)
    for entity, v in (
        ("/error/bands", err),
        ("/agents/x", x),
        ("/agents/r", r),
        ("/agents/r_hat", r_hat),
    ):
        at, got = series[entity]
        np.testing.assert_allclose(got, _bands(v[at]), atol=1e-9, rtol=0, err_msg=entity)
    comps = read_components(rrd)
    at, rows = comps["/error/worst_agents"]["TextLog:text"]
    np.testing.assert_array_equal(at, np.arange(steps))
    named = _worst_named(rows)
    for m in range(steps):  # largest |error| first, the lower id first among equals
        expect = sorted(range(n_agents), key=lambda i: (-abs(err[m, i]), i))[:worst]
        assert named[m] == expect, m
    np.testing.assert_allclose(
        series["/error/worst"][1], np.abs(np.take_along_axis(err, np.array(named), 1)), atol=1e-12
    )
    stages = np.stack([t[f"x_{p}"].reshape(steps, n_agents) for p in range(1, 11)], axis=-1)
    at, tensors = comps["/stages"]["Tensor:data"]
    assert len(at) > 0
    for m, (tensor,) in zip(at, tensors, strict=True):
        got = np.array(tensor["buffer"]).reshape(tensor["shape"])
        expect = np.array([[stages[m, list(b), p].mean() for b in blocks] for p in range(10)])
        np.testing.assert_allclose(got, expect, atol=1e-12, rtol=0)


AGGREGATE_ENTITIES = {
    "/tracking/error_norm",
    "/tracking/delta",
    "/tracking/lemma4",
    "/error/bands",
    "/error/worst",
    "/error/worst_agents",
    "/agents/r",
    "/agents/r_hat",
    "/agents/x",
    "/stages",
    "/network/graph",
    "/network/graph/links",
    "/network/delivery",
    "/network/drops/injected",
    "/network/drops/lost",
}


def test_a_1000_agent_recording_holds_aggregates_equal_to_the_trace(tmp_path: Path) -> None:
    """N = 1,000 on a geometric graph: a fixed set of entities (per agent there would be 4 N +
    3 |E| of them), each aggregate equal to its computation from the trace and the θ draws."""
    rrd, out, steps = tmp_path / "g.rrd", tmp_path / "g", 60
    sets = ["graph.agents=1000", "graph.radius=0.07"]
    res = cli(
        "simulate",
        str(Path(__file__).resolve().parents[1] / "configs" / "geometric_10k.toml"),
        *[a for s in sets for a in ("--set", s)],
        "--trials",
        "1",
        "--steps",
        str(steps),
        "--all-stages",
        "--out",
        str(out),
        "--rerun",
        f"save {rrd}",
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    comps = read_components(rrd)
    assert set(comps) - {"/__properties"} == AGGREGATE_ENTITIES
    _check_aggregates(rrd, out, steps, 1000, 5, [range(10 * b, 10 * b + 10) for b in range(100)])
    params = config.resolve(
        config.load(Path(__file__).resolve().parents[1] / "configs" / "geometric_10k.toml", sets)
    )
    drops, share = _link_counts(params, steps, seed=0)
    series = read_scalars(rrd)
    np.testing.assert_allclose(series["/network/delivery"][1], _bands(share), atol=1e-12)
    np.testing.assert_allclose(series["/network/drops/injected"][1], _bands(drops), atol=1e-9)
    np.testing.assert_array_equal(series["/network/drops/lost"][1], 0)
    shown = _check_views(rrd, steps)
    assert shown["the worst agents"] == ["/error/worst_agents"]
    nodes = comps["/network/graph"]["GraphNodes:node_ids"][1][0]
    assert nodes == [str(i) for i in range(1000)]


def test_the_monitor_logs_aggregates_past_the_configured_threshold(tmp_path: Path) -> None:
    """``dashboard.aggregate_above`` below N: a run's monitor logs the aggregates, here of the
    paper example's 4 agents with 3 heat map columns (blocks {0, 1}, {2}, {3})."""
    rrd, out, steps = tmp_path / "run.rrd", tmp_path / "run", 200
    res = cli(
        "run",
        "--steps",
        str(steps),
        "--all-stages",
        "--set",
        "dashboard.aggregate_above=3",
        "--set",
        "dashboard.worst=2",
        "--set",
        "dashboard.heat_columns=3",
        "--out",
        str(out),
        "--rerun",
        f"save {rrd}",
    )
    assert res.returncode == 0, res.stderr
    assert set(read_components(rrd)) - {"/__properties"} == AGGREGATE_ENTITIES
    _check_aggregates(rrd, out, steps, 4, 2, [range(0, 2), range(2, 3), range(3, 4)])
    _check_views(rrd, steps)
    # the monitor's per-link figures at the end: delivered over both directions / 2 T
    import json

    per_link = json.loads((out / "summary.json").read_text())["network"]["per_link"]
    got = {(d["receiver"], d["sender"]): d for d in per_link}
    share = [
        (got[(i, j)]["delivered"] + got[(j, i)]["delivered"]) / (2 * steps)
        for i, j in ((0, 1), (1, 2), (2, 3))
    ]
    at, rate = read_scalars(rrd)["/network/delivery"]
    assert at[-1] == steps - 1
    np.testing.assert_allclose(rate[-1], _bands(np.array([share]))[0], atol=1e-12)
