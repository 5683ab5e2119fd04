"""The runtime's modules one by one: the launcher protocol both ways, the lean agent path, input
errors of the clocks and the heartbeat."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.runtime import protocol
from dat_runtime.runtime.clock import Realtime
from dat_runtime.runtime.health import Heartbeat

from .helpers import cli

# -- the launcher protocol: what one side writes, the other reads --------------------------------


def test_ready_and_result_lines_are_read_back_by_the_launcher_side(
    capsys: pytest.CaptureFixture[str],
) -> None:
    report = {"agent": 3, "start": 0, "steps": 500, "links": {"2": {"lost": 1, "gone": 0}}}
    protocol.say("agent 3: people read this on stderr")
    protocol.announce_ready()
    protocol.announce_result(report)
    out = capsys.readouterr()
    lines = [line.strip() for line in out.out.splitlines()]
    assert out.err == "agent 3: people read this on stderr\n"  # stdout carries only the protocol
    assert [protocol.is_ready(line) for line in lines] == [True, False]
    assert protocol.last_result(lines) == report
    assert protocol.last_result(lines[:1]) is None  # no RESULT line yet


def test_the_last_result_counts_and_a_garbled_one_is_none() -> None:
    first, second = {"agent": 0, "steps": 1}, {"agent": 0, "steps": 2}
    lines = ["READY", "RESULT " + json.dumps(first), "RESULT " + json.dumps(second)]
    assert protocol.last_result(lines) == second
    assert protocol.last_result([*lines, "RESULT {not json"]) is None
    assert protocol.last_result(["RESULT [1, 2]"]) is None


@pytest.mark.parametrize("epoch", [1765560000.123456789, 0.1 + 0.2, 1e-9])
def test_go_carries_the_epoch_exactly(epoch: float) -> None:
    pipe = io.StringIO()
    protocol.send_go(pipe, epoch)
    assert protocol.wait_go(io.StringIO(pipe.getvalue())) == epoch


@pytest.mark.parametrize("line", ["", "GO\n", "GO 1 2\n", "go 1\n", "GO soon\n", "READY\n"])
def test_a_bad_go_line_is_a_transport_error(line: str) -> None:
    with pytest.raises(TransportError, match="expected 'GO <epoch>' from the launcher"):
        protocol.wait_go(io.StringIO(line))


# -- the lean agent path ---------------------------------------------------------------------------

# what an agent process must never load: the monitor's side, results, the dashboard, and the
# configuration and command-line code (pydantic, typer, rich)
_NOT_IN_AN_AGENT = (
    "dat_runtime.runtime.monitor",
    "dat_runtime.runtime.monitor_service",
    "dat_runtime.runtime.monitor_wire",
    "dat_runtime.runtime.journal",
    "dat_runtime.runtime.launcher",
    "dat_runtime.results",
    "dat_runtime.dashboard",
    "dat_runtime.config",
    "dat_runtime.settings",
    "dat_runtime.cli",
    "pydantic",
    "typer",
    "rich",
    "pyarrow",
    "rerun",
)


def test_the_agent_path_loads_nothing_of_the_monitor_results_dashboard_or_config() -> None:
    """Everything the agent's second stage (python -m dat_runtime with a plan) imports, and what
    agent_main needs, in a fresh interpreter: none of the modules above is loaded."""
    code = (
        "import sys, json\n"
        "import dat_runtime.runtime.agent_exec\n"
        "from dat_runtime.runtime import agent_process, session, signals, protocol\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    loaded = set(json.loads(res.stdout))
    assert "dat_runtime.runtime.agent_process" in loaded and "zenoh" in loaded
    assert sorted(m for m in loaded if m.split(".")[0] in {"pydantic", "typer", "rich"}) == []
    assert [m for m in _NOT_IN_AN_AGENT if m in loaded] == []


# -- input errors are ConfigError, and the CLI prints them as one line, exit 2 --------------------


@pytest.mark.parametrize(
    ("period_s", "fraction", "field"),
    [
        (0.0, 0.8, "runtime.period_ms"),
        (-0.02, 0.8, "runtime.period_ms"),
        (math.inf, 0.8, "runtime.period_ms"),
        (0.02, 0.0, "runtime.collect_fraction"),
        (0.02, 1.5, "runtime.collect_fraction"),
    ],
)
def test_a_bad_realtime_clock_is_a_config_error(
    period_s: float, fraction: float, field: str
) -> None:
    with pytest.raises(ConfigError, match=f"^{field}: "):
        Realtime(period_s, 0.0, fraction)


def test_a_realtime_step_begun_past_its_collect_deadline_is_an_overrun() -> None:
    """A step that starts more than ``collect_fraction`` of a period late counts once; the first
    step of the loop never does.  Every third step here takes three periods, so at least the step
    after each of them starts two periods late."""
    clock = Realtime(0.01, time.time() - 1.0, 0.8)  # the epoch long past: step 0 starts late
    slow = 0
    for m in clock.steps(12):
        if m % 3 == 0:
            time.sleep(0.03)
            slow += 1
    assert slow <= clock.overruns <= 11


@pytest.mark.parametrize("interval_s", [0.0, -1.0, math.inf, math.nan])
def test_a_bad_heartbeat_interval_is_a_config_error(tmp_path: Path, interval_s: float) -> None:
    with pytest.raises(ConfigError, match=r"^--heartbeat-s .*: must be a finite number"):
        Heartbeat(tmp_path / "hb.json", role="agent", interval_s=interval_s)


def test_the_cli_prints_a_heartbeat_error_as_one_line_and_exits_2(tmp_path: Path) -> None:
    path = tmp_path / "no" / "such" / "dir" / "hb.json"
    res = cli("router", "--heartbeat", str(path), timeout=60)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        f"error: heartbeat {path}: cannot write: No such file or directory"
    ]
