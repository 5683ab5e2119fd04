"""Fault plans (``[[faults]]``, ``run --faults``): the validation's one-line errors, how a plan
file is laid over the config, and the measures the summary records (on made-up data with known
answers).  The shipped plans run for real in tests/test_fault_plans_run.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.errors import ConfigError
from dat_runtime.runtime.fault_plan import Progress, check_plan
from dat_runtime.runtime.supervision import UNDER_BOUND_WINDOW, TrackingErrors

from .helpers import cli

ROOT = Path(__file__).resolve().parents[1]


def _plan(*faults: str, sets: tuple[str, ...] = ()) -> config.Config:
    cfg = config.load(None, [f"faults=[{', '.join(faults)}]", *sets])
    config.resolve(cfg)
    return cfg


@pytest.mark.parametrize(
    ("faults", "sets", "message"),
    [
        (
            "{kind='kill-agent', agent=7, at_step=10}",
            (),
            "faults[0].agent: 7 is not an agent of the graph (agents 0..3)",
        ),
        (
            "{kind='stop-agent', agent=1, at_step=1000, for_s=1.0}",
            (),
            "faults[0].at_step: 1000 is past the run's last step 999 (run.steps = 1000)",
        ),
        (
            "{kind='stop-agent', agent=1, at_step=10, for_s=-1.0}",
            (),
            "faults[0].for_s: Input should be greater than 0",
        ),
        (
            "{kind='cut-agent', agent=1, at_step=10, for_s=0.0}",
            (),
            "faults[0].for_s: Input should be greater than 0",
        ),
        (
            "{kind='restart-router', at_s=1.0, down_s=-0.5}",
            (),
            "faults[0].down_s: Input should be greater than or equal to 0",
        ),
        ("{kind='kill-monitor', at_step=-1}", (), "faults[0].at_step: Input should be greater"),
        ("{kind='kill-monitor'}", (), "faults[0]: give at_step or at_s (exactly one)"),
        (
            "{kind='kill-monitor', at_step=1, at_s=1.0}",
            (),
            "faults[0]: give at_step or at_s (exactly one)",
        ),
        ("{kind='kill-monitor', at_step=1, agent=2}", (), "faults[0].agent: unknown key"),
        ("{kind='explode', at_step=1}", (), "faults[0]: Input tag 'explode' found using 'kind'"),
        (
            "{kind='kill-monitor', at_s=20.0}",
            ("runtime.clock='realtime'", "runtime.period_ms=10.0"),
            "faults[0].at_s: 20 s is past the end of the run (1000 steps of 10 ms = 10 s)",
        ),
    ],
)
def test_a_bad_fault_is_refused_in_one_line(
    faults: str, sets: tuple[str, ...], message: str
) -> None:
    with pytest.raises(ConfigError) as err:
        _plan(faults, sets=sets)
    assert str(err.value).startswith(message), str(err.value)
    assert "\n" not in str(err.value)


def _check(cfg: config.Config, **kwargs: object) -> None:
    opts = {
        "restart": "on-failure",
        "max_restarts": 2,
        "monitor_restarts": 3,
        "router": False,
        "security": False,
    }
    check_plan(cfg, **(opts | kwargs))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("faults", "kwargs", "message"),
    [
        (
            ["{kind='kill-agent', agent=2, at_step=10}"],
            {"restart": "never"},
            "faults[0] (kill-agent agent 2): needs --restart on-failure",
        ),
        (
            ["{kind='kill-agent', agent=2, at_step=10}"] * 3,
            {},
            "faults[2] (kill-agent agent 2): agent 2 is killed 3 times but --max-restarts is 2",
        ),
        (
            ["{kind='kill-monitor', at_step=10}"] * 4,
            {},
            "faults[3] (kill-monitor): the monitor is killed 4 times but it is started again at "
            "most 3 times",
        ),
        (
            ["{kind='restart-router', at_step=10}"],
            {},
            "faults[0] (restart-router): needs a router that run starts (--router)",
        ),
        (
            ["{kind='cut-agent', agent=1, at_step=10, for_s=1.0}"],
            {},
            "faults[0] (cut-agent agent 1): needs a router that run starts (--router): the "
            "agent's one link, to the router, then goes through a relay that the cut stalls",
        ),
        (
            ["{kind='kill-monitor', at_step=10}"],
            {"router": True, "security": True},
            "--router: a secured run (--security-dir) uses the router of its layout",
        ),
    ],
)
def test_a_fault_run_cannot_carry_out_is_refused(
    faults: list[str], kwargs: dict, message: str
) -> None:
    with pytest.raises(ConfigError) as err:
        _check(_plan(*faults), **kwargs)
    assert str(err.value).startswith(message), str(err.value)


def test_a_plan_run_can_carry_out_passes() -> None:
    cfg = _plan(
        "{kind='kill-agent', agent=2, at_step=10}",
        "{kind='kill-agent', agent=2, at_s=2.0}",
        "{kind='stop-agent', agent=0, at_step=20, for_s=0.5}",
        "{kind='kill-monitor', at_step=30}",
        "{kind='restart-router', at_step=40, down_s=0.2}",
    )
    _check(cfg, router=True)
    assert [f.kind for f in cfg.faults] == [
        "kill-agent",
        "kill-agent",
        "stop-agent",
        "kill-monitor",
        "restart-router",
    ]


def test_the_cli_refuses_a_bad_plan_before_anything_starts(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text("[[faults]]\nkind = 'kill-agent'\nagent = 9\nat_step = 5\n")
    out = tmp_path / "never-created"
    res = cli("run", "--faults", str(plan), "--restart", "on-failure", "--out", str(out))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "error: faults[0].agent: 9 is not an agent of the graph (agents 0..3)"
    ]
    assert not out.exists()
    # the shipped kill plan without the restart policy it needs
    res = cli(
        "run", "--faults", str(ROOT / "configs" / "faults-kill-agent.toml"), "--out", str(out)
    )
    assert res.returncode == 2
    assert res.stderr.startswith(
        "error: faults[0] (kill-agent agent 2): needs --restart on-failure"
    )
    assert not out.exists()
    empty = tmp_path / "empty.toml"
    empty.write_text("[run]\nsteps = 10\n")
    res = cli("run", "--faults", str(empty), "--out", str(out))
    assert res.returncode == 2
    assert res.stderr.strip() == f"error: {empty}: a fault plan needs at least one [[faults]] table"


def test_a_plan_file_is_laid_over_the_config(tmp_path: Path) -> None:
    """Tables merge key by key; the plan's [[faults]] replace the config's; --set comes last."""
    base = tmp_path / "base.toml"
    base.write_text(
        (ROOT / "configs" / "paper_example.toml").read_text()
        + "\n[[faults]]\nkind = 'kill-monitor'\nat_step = 1\n"
    )
    plan = tmp_path / "plan.toml"
    plan.write_text(
        "[run]\nsteps = 3000\n\n[[faults]]\nkind = 'stop-agent'\nagent = 1\nat_s = 1.0\n"
        "for_s = 2.0\n"
    )
    cfg = config.load(base, ["run.seed=9"], plan)
    assert (cfg.run.steps, cfg.run.seed) == (3000, 9)
    assert cfg.network.drop_prob == 0.5  # from the base, untouched
    assert [(f.kind, f.at_s) for f in cfg.faults] == [("stop-agent", 1.0)]


@pytest.mark.parametrize("name", ["kill-agent", "stop-agent", "monitor-and-router"])
def test_the_shipped_plans_validate(name: str) -> None:
    cfg = config.load(None, None, ROOT / "configs" / f"faults-{name}.toml")
    config.resolve(cfg)
    _check(cfg, router=True)
    assert cfg.faults


def test_progress_measures_the_longest_wait_around_a_fault(tmp_path: Path) -> None:
    """Advances at t = 0, 1, 2, 5, 6: the gap 2 → 5 overlaps a fault in [2.5, 3]; before and
    after it the gaps are 1."""
    p = Progress(tmp_path, 1)
    p.advances[0] = [(t, k, 7) for k, t in enumerate([0.0, 1.0, 2.0, 5.0, 6.0])]
    assert p.longest_wait(0, 2.5, 3.0) == 3.0
    assert p.longest_wait(0, 0.2, 0.8) == 1.0
    assert p.longest_wait(0, 6.5, 7.0) == 0.0  # no advance after it yet
    p.advances[0].append((6.5, 5, 8))  # a restarted process (another pid)
    assert p.back_after(0, 2.5, 7) == 6.5
    assert p.back_after(0, 2.5, None) == 5.0


def test_tracking_errors_count_the_steps_until_under_the_bound() -> None:
    """An error that decays as 10·0.9^k from the rejoin step: its windowed mean is first under
    the bound at the closed-form step."""
    w, bound, rejoin = UNDER_BOUND_WINDOW, 0.5, 100
    k = np.arange(1000)
    e = np.where(k >= rejoin, 10.0 * 0.9 ** np.clip(k - rejoin, 0, None), 0.1)
    errors = np.stack([e, np.full(1000, 0.2)], axis=1)
    errors[50:rejoin, 0] = np.nan  # the victim's gap
    got = TrackingErrors(errors, bound).after(rejoin, [0], "rejoin")
    # mean of 10·0.9^j over j = d … d+w−1 is 10·0.9^d·(1−0.9^w)/(w·0.1)
    d = int(np.ceil(np.log(bound * w * 0.1 / (10 * (1 - 0.9**w))) / np.log(0.9)))
    assert got == {"error_at_rejoin": 10.0, "steps_until_under_bound": d}
    assert TrackingErrors(errors, bound).after(None, [0], "rejoin")["error_at_rejoin"] is None
    never = TrackingErrors(errors, 0.01).after(rejoin, [0, 1], "fault_end")
    assert never == {"error_at_fault_end": 10.0, "steps_until_under_bound": None}


@pytest.mark.parametrize("per_process", ["2", "'auto'"])
def test_a_plan_is_refused_for_pooled_agents(per_process: str) -> None:
    cfg = _plan(
        "{kind='kill-agent', agent=2, at_step=10}",
        sets=(f"runtime.agents_per_process={per_process}",),
    )
    with pytest.raises(ConfigError) as err:
        _check(cfg)
    assert str(err.value).startswith("[[faults]]: a fault plan runs with one agent per process")
