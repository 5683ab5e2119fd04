"""Helpers the tests share: the CLI as a subprocess, the trace of a results directory, a flood of
messages from a background thread, and the processes of a run."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from dat_runtime import settings
from dat_runtime.core.agent import AgentCore
from dat_runtime.results import read_trace
from dat_runtime.runtime.agent import run_agent
from dat_runtime.runtime.clock import Lockstep
from dat_runtime.runtime.monitor import TraceAssembler
from dat_runtime.runtime.sensor import SimulatedSensor
from dat_runtime.transport.inprocess import InProcessHub
from dat_runtime.transport.shim import FaultShim, GilbertElliott

PYTHON_M = (sys.executable, "-m", "dat_runtime")


def require(present: bool, what: str) -> None:
    """Skip the calling test when a prerequisite ``what`` is missing; under CI (the variable CI
    set), where every prerequisite is installed, fail it instead."""
    if present:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{what} is missing, and CI must run this test")
    pytest.skip(f"needs {what}")


def environment(extra: dict[str, str] | None = None, unset: Sequence[str] = ()) -> dict[str, str]:
    """This process's environment without any DAT_* setting, ZENOH_CONFIG or variable named in
    ``unset``, plus ``extra``."""
    base = {
        k: v
        for k, v in os.environ.items()
        if not settings.is_settings_variable(k) and k not in unset
    }
    return {**base, **(extra or {})}


def cli(
    *args: str,
    timeout: float = 300,
    env: dict[str, str] | None = None,
    unset: Sequence[str] = (),
    cwd: Path | None = None,
) -> subprocess.CompletedProcess[str]:
    """``python -m dat_runtime ARGS`` to its end, output captured.  With ``env`` or ``unset``, the
    child sees :func:`environment` (``env``, ``unset``); else this process's environment."""
    return subprocess.run(
        [*PYTHON_M, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=None if env is None and not unset else environment(env, unset),
        cwd=cwd,
    )


def start(
    *args: str,
    stdin: int | IO[str] | None = None,
    stdout: int = subprocess.PIPE,
    env: dict[str, str] | None = None,
    new_session: bool = False,
    under: Sequence[str] = (),
) -> subprocess.Popen[str]:
    """``python -m dat_runtime ARGS`` in the background, stdout (unless told otherwise) and stderr
    piped (``env`` as in :func:`cli`; ``new_session``: in a process group of its own, as a
    terminal's job is; ``under``: a command that runs it, such as ``ip netns exec NS``)."""
    return subprocess.Popen(
        [*under, *PYTHON_M, *args],
        stdin=stdin,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
        env=None if env is None else environment(env),
        start_new_session=new_session,
    )


def trace(out: Path, steps: int | None = None, trial: int | None = None) -> dict[str, np.ndarray]:
    """The results directory's trace, one array per column; only trial ``trial`` if given; with
    ``steps``, every column reshaped to (steps, agents)."""
    table = read_trace(out)
    cols = {c: table.column(c).to_numpy() for c in table.column_names}
    if trial is not None:
        keep = cols["trial"] == trial
        cols = {c: v[keep] for c, v in cols.items()}
    if steps is not None:
        cols = {c: v.reshape(steps, -1) for c, v in cols.items()}
    return cols


@contextmanager
def flood(send: Callable[[int], None], pause_s: float) -> Iterator[list[int]]:
    """Call ``send(0)``, ``send(1)``, … on a background thread, ``pause_s`` apart, for as long as
    the ``with`` block runs.  Yields a one-item list holding how many calls have returned; an
    exception raised by ``send`` is raised again when the block ends."""
    stop = threading.Event()
    calls = [0]
    failed: list[BaseException] = []

    def loop() -> None:
        try:
            while not stop.is_set():
                send(calls[0])
                calls[0] += 1
                time.sleep(pause_s)
        except BaseException as e:
            failed.append(e)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield calls
    finally:
        stop.set()
        thread.join()
    if failed:
        raise failed[0]


class Lines:
    """Reads a text stream on a thread; ``wait_for(test)`` blocks until a line passes ``test``."""

    def __init__(self, stream: IO[str], on_line: Callable[[str], None] | None = None) -> None:
        self.lines: list[str] = []
        self._on_line = on_line
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def until_closed(self, timeout: float) -> str:
        """Wait for the end of the stream (the process exited); everything it wrote."""
        self._thread.join(timeout)
        return self.text()

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
            if self._on_line is not None:
                self._on_line(line)

    def wait_for(self, test: Callable[[str], bool], timeout: float) -> bool:
        """Whether a line passing ``test`` was seen within ``timeout`` seconds."""
        with self._cond:
            return self._cond.wait_for(lambda: any(test(x) for x in self.lines), timeout)

    def text(self) -> str:
        """Every line read so far."""
        with self._cond:
            return "\n".join(self.lines)


def children(pid: int) -> list[int]:
    """The PIDs of ``pid``'s child processes."""
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def agent_pid(launcher: int, agent: int) -> int | None:
    """The PID of agent ``agent``'s process among the launcher's children, if it runs."""
    for pid in children(launcher):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in argv and b"--id" in argv and argv[argv.index(b"--id") + 1] == b"%d" % agent:
            return pid
    return None


def monitor_pid(out: Path) -> int | None:
    """The PID of the monitor process writing the results directory ``out``, if it runs."""
    found = subprocess.run(
        ["pgrep", "-f", f"dat_runtime monitor {out}"], capture_output=True, text=True
    )
    pids = [int(p) for p in found.stdout.split()]
    return pids[0] if pids else None


def no_children_left(out: Path) -> None:
    """No agent or monitor of this run (their command lines name its results dir) is running."""
    found = subprocess.run(
        ["pgrep", "-f", f"dat_runtime (agent|monitor) {out}"], capture_output=True, text=True
    )
    assert found.stdout.strip() == "", f"left running: {found.stdout}"


def inprocess_run(
    params: Any, steps: int, seed: int, telemetry_every: int = 1, journal_dir: Any = None
) -> tuple[Any, list]:
    """Every agent's loop (:func:`~dat_runtime.runtime.agent.run_agent`) behind its fault shim
    (the params' drops, latency and bursts) over the in-process transport, one lockstep thread
    per agent; returns the monitor's assembled trace and each agent's result.  ``journal_dir``:
    each agent also keeps its journal there (:mod:`dat_runtime.runtime.agent_journal`)."""
    from dat_runtime.runtime.agent_journal import AgentJournal

    asm = TraceAssembler(params, steps)
    lock = threading.Lock()

    def sink(msg: Any) -> None:
        with lock:
            assert asm.add(msg.agent, msg.step, np.array(msg.values))

    hub = InProcessHub(
        {i: [j for j, _ in params.neighbours(i)] for i in range(params.n_agents)},
        n=params.stages,
        timeout=30.0,
        telemetry_sink=sink,
    )
    transports = [hub.transport(i) for i in range(params.n_agents)]
    results: list = [None] * params.n_agents
    errors: list[BaseException] = []
    burst = None if params.burst is None else GilbertElliott(*params.burst)

    def agent(i: int) -> None:
        drop = {j: p for j, p in params.neighbours(i)}
        with FaultShim(
            transports[i],
            seed=seed,
            drop_prob=drop,
            model=params.drop_model,
            latency=params.latency,
            burst=burst,
            tau=params.tau,
            stages=params.stages,
        ) as t:
            journal = None
            if journal_dir is not None:
                journal = AgentJournal(
                    journal_dir,
                    run="dat",
                    agent=i,
                    steps=steps,
                    seed=seed,
                    stages=params.stages,
                    rejoin=False,
                )
                journal.begin(0)
            try:
                results[i] = run_agent(
                    AgentCore(params, i, command=t.command),
                    t,
                    Lockstep(),
                    SimulatedSensor(params, i, seed),
                    steps,
                    telemetry_every=telemetry_every,
                    journal=journal,
                )
            except BaseException as err:  # surfaced below
                errors.append(err)
            finally:
                if journal is not None:
                    journal.close()

    threads = [threading.Thread(target=agent, args=(i,)) for i in range(params.n_agents)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert all(not t.is_alive() for t in threads)
    return asm, results
