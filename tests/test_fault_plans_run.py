"""Each shipped fault plan (configs/faults-*.toml) run as its header says: summary.json's record
of what was injected matches the plan, and what it says was observed matches the trace and the
monitor's own counters.  No timing assertions: the only times compared are the plan's durations,
which the record must cover."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.core import theory
from dat_runtime.runtime.fault_plan import HEARTBEAT_S
from dat_runtime.runtime.supervision import UNDER_BOUND_WINDOW
from dat_runtime.sim import simulate

from .helpers import cli, no_children_left, trace

ROOT = Path(__file__).resolve().parents[1]
# the command line each plan's header gives
OPTIONS = {
    "kill-agent": ["--restart", "on-failure"],
    "stop-agent": [],
    "monitor-and-router": ["--router"],
    "cut-agent": ["--router"],
}


def _run(tmp_path: Path, name: str) -> tuple[config.Config, dict, dict[str, np.ndarray]]:
    plan = ROOT / "configs" / f"faults-{name}.toml"
    assert f"dat-runtime run --faults configs/faults-{name}.toml" in plan.read_text()
    out = tmp_path / name
    res = cli("run", "--faults", str(plan), *OPTIONS[name], "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    no_children_left(out)
    cfg = config.load(None, None, plan)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps_recorded"] == cfg.run.steps
    faults = summary["faults"]
    print(name, json.dumps(faults["injected"], indent=1))
    # one record per fault of the plan, in its order, as the plan said
    assert faults["not_injected"] == []
    assert [r["fault"] for r in faults["injected"]] == list(range(len(cfg.faults)))
    for rec, f in zip(faults["injected"], cfg.faults, strict=True):
        assert rec["kind"] == f.kind and rec.get("agent") == getattr(f, "agent", None)
        assert rec["planned"] == {"at_step": f.at_step}
        assert rec["injected_at_step"] >= f.at_step  # lockstep: once the step was reached
        assert "skipped" not in rec and "error" not in rec
        who = f" agent {rec['agent']}" if "agent" in rec else ""
        assert f"fault {rec['fault']} ({f.kind}{who}): at step {rec['injected_at_step']}," in (
            res.stdout.replace("\n", " ")  # the terminal may wrap the line
        )
    return cfg, summary, trace(out, cfg.run.steps)


def _errors(t: dict[str, np.ndarray], params) -> tuple[np.ndarray, float]:
    r_bar = np.nanmean(t["r"], axis=1, keepdims=True)
    bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
    return np.abs(t["x"] - r_bar), bound


def _steps_under(e: np.ndarray, bound: float) -> int | None:
    """The first d with mean(e[d : d + w]) < bound, by a plain loop."""
    w = UNDER_BOUND_WINDOW
    for d in range(len(e) - w + 1):
        if e[d : d + w].mean() < bound:
            return d
    return None


def _lost_from(summary: dict, sender: int) -> int:
    """Messages from ``sender`` its neighbours lost, by the monitor's per-link counters."""
    return sum(link["lost"] for link in summary["network"]["per_link"] if link["sender"] == sender)


@pytest.mark.slow
def test_kill_agent_plan(tmp_path: Path) -> None:
    cfg, summary, t = _run(tmp_path, "kill-agent")
    params = config.resolve(cfg)
    (rec,) = summary["faults"]["injected"]
    a = summary["faults"]["per_agent"][2]
    assert (a["failures"], a["exit_statuses"], a["restarts"], a["finished"]) == (1, [-9], 1, True)
    rejoin = a["rejoined_at"]
    assert rec["injected_at_step"] <= rejoin < cfg.run.steps
    obs = rec["observed"]
    assert obs["messages_lost"] == a["neighbours_saw_lost"] == _lost_from(summary, 2)
    # the neighbours held for the restart, no longer than the lockstep rules allow
    rt = cfg.runtime
    for j in ("1", "3"):
        assert 0 < obs["neighbours_waited_s"][j] <= rt.timeout_s + rt.timeout_s + 2 * HEARTBEAT_S
    # the error at the rejoin and the steps until it is under the bound, from the trace
    e, bound = _errors(t, params)
    assert obs["error_at_rejoin"] == pytest.approx(e[rejoin, 2], abs=1e-12)
    assert obs["error_at_rejoin"] > 5 * bound  # fresh state, x = 20
    assert obs["steps_until_under_bound"] == _steps_under(e[rejoin:, 2], bound)
    assert obs["steps_until_under_bound"] is not None
    for i in (0, 1, 3):  # the agents that stayed up miss no step
        assert np.isfinite(t["x"][:, i]).all()
    assert np.isfinite(t["x"][rejoin:, 2]).all()


@pytest.mark.slow
def test_stop_agent_plan(tmp_path: Path) -> None:
    """A stop shorter than the lease and the timeout: the neighbours wait it out, nothing is
    lost, and the run is the simulator's."""
    cfg, summary, t = _run(tmp_path, "stop-agent")
    (f,) = cfg.faults
    (rec,) = summary["faults"]["injected"]
    assert rec["ended_at_s"] - rec["injected_at_s"] >= f.for_s
    assert rec["ended_at_step"] == rec["injected_at_step"]  # a stopped agent does not advance
    obs = rec["observed"]
    assert obs["messages_lost"] == 0 == _lost_from(summary, f.agent)
    for j in ("0", "2"):  # the whole stop, less the heartbeat's resolution
        assert obs["neighbours_waited_s"][j] >= f.for_s - 2 * HEARTBEAT_S
    sim = simulate(config.resolve(cfg), trials=1, steps=cfg.run.steps, seed=cfg.run.seed)
    np.testing.assert_allclose(t["x"], sim.x[:, 0], atol=1e-9, rtol=0)


@pytest.mark.slow
def test_monitor_and_router_plan(tmp_path: Path) -> None:
    """The monitor killed, then the router restarted: the monitor was started again and
    recovered what it missed, the agents held through the outage, and the trace is complete and
    the simulator's."""
    cfg, summary, t = _run(tmp_path, "monitor-and-router")
    kill, restart = summary["faults"]["injected"]
    assert summary["recovery"]["monitor_starts"] == 2
    router = cfg.faults[1]
    assert restart["ended_at_s"] - restart["injected_at_s"] >= router.down_s
    for rec in (kill, restart):
        assert rec["observed"]["messages_lost"] == 0
    assert sum(summary["network"]["per_agent"]["lost"]) == 0
    for waited in restart["observed"]["neighbours_waited_s"].values():
        assert waited >= router.down_s - 2 * HEARTBEAT_S  # every agent held while it was down
    sim = simulate(config.resolve(cfg), trials=1, steps=cfg.run.steps, seed=cfg.run.seed)
    assert np.isfinite(t["x"]).all()
    np.testing.assert_allclose(t["x"], sim.x[:, 0], atol=1e-9, rtol=0)


@pytest.mark.slow
def test_cut_agent_plan(tmp_path: Path) -> None:
    """A cut longer than the lease: the router closed the cut agent's session, so its neighbours
    saw it go and come back, held for it the whole cut (runtime.restart_wait_s), and recovered
    what the cut held up: nothing is lost, and the run is the simulator's."""
    cfg, summary, t = _run(tmp_path, "cut-agent")
    (f,) = cfg.faults
    assert f.for_s * 1000 > cfg.runtime.lease_ms
    (rec,) = summary["faults"]["injected"]
    assert rec["ended_at_s"] - rec["injected_at_s"] >= f.for_s
    a = summary["faults"]["per_agent"][f.agent]
    assert (a["failures"], a["restarts"], a["finished"]) == (0, 0, True)
    degree = len(config.resolve(cfg).neighbours(f.agent))
    assert a["neighbours_saw_gone"] == a["neighbours_saw_back"] == degree
    obs = rec["observed"]
    assert obs["messages_lost"] == 0 == _lost_from(summary, f.agent)
    assert sum(summary["network"]["per_agent"]["lost"]) == 0
    for j in ("0", "2"):  # the whole cut, less the heartbeat's resolution
        assert obs["neighbours_waited_s"][j] >= f.for_s - 2 * HEARTBEAT_S
    sim = simulate(config.resolve(cfg), trials=1, steps=cfg.run.steps, seed=cfg.run.seed)
    np.testing.assert_allclose(t["x"], sim.x[:, 0], atol=1e-9, rtol=0)
