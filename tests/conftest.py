"""Shared helpers: configurations built from the embedded paper example plus overrides."""

from __future__ import annotations

from pathlib import Path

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


def wait_for(pred, timeout: float, what: str, every: float = 0.1) -> None:
    """Poll ``pred()`` every ``every`` s until it is true; AssertionError after ``timeout`` s."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def stop(*procs, grace_s: float = 30.0) -> None:
    """Stop the processes a test started that still run: SIGTERM to each, then SIGKILL to any
    still running ``grace_s`` s later."""
    import signal
    import subprocess
    import time

    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(timeout=max(end - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def pytest_configure(config: pytest.Config) -> None:
    """The suite's processes take SIGINT as a terminal's foreground job does, whatever started
    the suite: a shell without job control starts a background job with SIGINT ignored, every
    child inherits that, and Python then raises no KeyboardInterrupt, so a test's Ctrl-C (the
    sweep's, the dashboard's) would do nothing.  A handler set here is reset to the default in
    each child at its exec."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


# not DAT_*: the launcher keeps DAT_* settings from its children, and the mark must reach them
_SESSION_MARK = "TEST_SESSION_OF_DAT_RUNTIME"


def _our_processes() -> set[int]:
    """PIDs of the dat-runtime agent, monitor, router and bench processes and the Rerun web
    viewers this session started.

    Every child inherits the session's mark in its environment, so processes of other sessions on
    the same machine are never counted (nor stopped).
    """
    import os
    import subprocess

    out = subprocess.run(
        ["pgrep", "-f", r"dat_runtime (agent|monitor|router|run)|bench_exchange|rerun --serve-web"],
        capture_output=True,
        text=True,
    )
    mark = f"{_SESSION_MARK}={os.environ.get(_SESSION_MARK, '')}".encode()
    ours = set()
    for pid in (int(p) for p in out.stdout.split()):
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if mark in env:
            ours.add(pid)
    return ours


@pytest.fixture(scope="session", autouse=True)
def nothing_left_running():
    """Every process a test starts, it stops: checked once the whole session is over."""
    import os
    import secrets
    import signal
    import time

    os.environ[_SESSION_MARK] = secrets.token_hex(8)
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
