"""Shared helpers: configurations built from the embedded paper example plus overrides."""

from __future__ import annotations

import os

import pytest

from dat_runtime import config
from dat_runtime.core.params import Params


def paper(*overrides: str, allow_inadmissible: bool = False) -> Params:
    """The paper example (Sec. sim) with ``dotted.key=value`` overrides."""
    return config.resolve(config.load(None, list(overrides)), allow_inadmissible=allow_inadmissible)


# The exact, noise-free variant: no drops, no process noise, a Kalman filter that starts on the true
# reference with p(0) = 0 (so its gain is 0 and measurement noise never enters), and constant
# references (zero input), so the limit is reached to machine precision.
EXACT = (
    "network.drop_prob=0.0",
    "reference.phi=0.0",
    "reference.input={kind='zero'}",
    "init.r_hat=[1.0, 2.0, 3.0, 4.0]",
    "init.p=0.0",
)


@pytest.fixture
def paper_params() -> Params:
    return paper()


# every process this test session starts inherits this mark, so the check below looks at (and
# kills) only this session's processes, not those of another session running on the same host
_MARK = f"DAT_RUNTIME_TEST_SESSION={os.getpid()}"
os.environ["DAT_RUNTIME_TEST_SESSION"] = str(os.getpid())


def _ours(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/environ", "rb") as f:
            return _MARK.encode() in f.read().split(b"\0")
    except OSError:
        return False


def _our_processes() -> set[int]:
    """PIDs of this session's dat-runtime agent, monitor, router and bench processes now
    running."""
    import subprocess

    out = subprocess.run(
        ["pgrep", "-f", r"dat_runtime (agent|monitor|router|run)|bench_exchange"],
        capture_output=True,
        text=True,
    )
    return {pid for pid in map(int, out.stdout.split()) if _ours(pid)}


@pytest.fixture(scope="session", autouse=True)
def nothing_left_running():
    """Every process a test starts, it stops: checked once the whole session is over."""
    import signal
    import time

    before = _our_processes()
    yield
    deadline = time.monotonic() + 10
    while (left := _our_processes() - before) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in left:  # do not leave them behind even when failing
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left running after the tests: {sorted(left)}"
