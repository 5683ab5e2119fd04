"""The runtime's modules one by one: the launcher protocol both ways, the lean agent path, input
errors of the clocks and the heartbeat."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from dat_runtime.errors import ConfigError
from dat_runtime.runtime.clock import Realtime
from dat_runtime.runtime.health import Heartbeat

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


@pytest.mark.parametrize("interval_s", [0.0, -1.0, math.inf, math.nan])
def test_a_bad_heartbeat_interval_is_a_config_error(tmp_path: Path, interval_s: float) -> None:
    with pytest.raises(ConfigError, match=r"^--heartbeat-s .*: must be a finite number"):
        Heartbeat(tmp_path / "hb.json", role="agent", interval_s=interval_s)


def test_the_cli_prints_a_heartbeat_error_as_one_line_and_exits_2(tmp_path: Path) -> None:
    path = tmp_path / "no" / "such" / "dir" / "hb.json"
    res = subprocess.run(
        [sys.executable, "-m", "dat_runtime", "router", "--heartbeat", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        f"error: heartbeat {path}: cannot write: No such file or directory"
    ]
