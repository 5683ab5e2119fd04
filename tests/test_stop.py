"""The launcher's stop path returns within its bound whatever state its children are in.

The children are stopped (SIGSTOP), already ended (zombies), in the middle of a slow exit,
ignoring SIGTERM, or have a child of their own that keeps their stdout open, and are met in every
order; the bound is :func:`~dat_runtime.runtime.children.stop_bound` of the grace (a correctness
property: a stop path that waits without a deadline hangs for ever).  Signals that reach the
launcher while it polls its children never leave a :class:`subprocess.Popen` unable to reap one.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dat_runtime.runtime.children import Child, start_child, stop_all, stop_bound
from dat_runtime.runtime.launcher import signals_noted, stop_path_bound
from dat_runtime.runtime.signals import STOP_SIGNALS, Stopped

from .helpers import Lines, agent_pid, children, monitor_pid, no_children_left, start

# each script prints READY once its handlers are in place; the grandchild one prints its child's
# pid first, so the test can end it
_PRELUDE = "import os, signal, subprocess, sys, time\n"
SCRIPTS = {
    # ends at once on SIGTERM (exit status 3, to tell it from a SIGKILL)
    "clean": "signal.signal(signal.SIGTERM, lambda *a: os._exit(3))\n",
    # SIGTERM begins an exit that takes 0.5 s, well inside the grace
    "slow": "signal.signal(signal.SIGTERM, lambda *a: (time.sleep(0.5), os._exit(3)))\n",
    # only SIGKILL ends it
    "deaf": "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n",
    # ends on SIGTERM, but its own child keeps the stdout pipe open for another minute
    "parent": (
        "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print('GRANDCHILD', g.pid, flush=True)\n"
        "signal.signal(signal.SIGTERM, lambda *a: os._exit(3))\n"
    ),
    # has ended by the time the stop comes: a zombie nobody has reaped
    "gone": "print('READY', flush=True); os._exit(5)\n",
}
EXPECTED = {"clean": 3, "slow": 3, "deaf": -signal.SIGKILL, "parent": 3, "gone": 5}
GRACE_S = 1.0


def _start(kind: str, name: str) -> Child:
    body = _PRELUDE + SCRIPTS[kind] + "print('READY', flush=True)\nwhile True: time.sleep(1)\n"
    return start_child(name, [sys.executable, "-c", body], None)


def _grandchildren(kids: list[Child]) -> list[int]:
    return [int(x.split()[1]) for c in kids for x in c.lines if x.startswith("GRANDCHILD ")]


@pytest.mark.parametrize("order", ["forward", "reversed", "shuffled"])
def test_stop_all_returns_within_its_bound_in_every_state_and_order(order: str) -> None:
    """Every kind of child, running and stopped, as agents, as the monitor and as a router:
    stop_all reaps every one within stop_bound(grace), a stopped child acts on SIGTERM (it is
    continued), and only the one that ignores SIGTERM is SIGKILLed."""
    cases = []  # (kind, stopped, name)
    for role in ("agent", "monitor", "router"):
        for kind in SCRIPTS:
            for stopped in (False, True) if kind != "gone" else (False,):
                name = role if role != "agent" else f"agent {len(cases)}"
                cases.append((kind, stopped, name))
    if order == "reversed":
        cases.reverse()
    elif order == "shuffled":
        random.Random(7).shuffle(cases)
    kids = [_start(kind, name) for kind, _, name in cases]
    try:
        for c in kids:
            assert c.ready.wait(60), c.name
        for (kind, stopped, _), c in zip(cases, kids, strict=True):
            if kind == "gone":
                assert c.drain(30)  # ended; not reaped
            if stopped:
                os.kill(c.proc.pid, signal.SIGSTOP)
        begin = time.monotonic()
        unreaped = stop_all(kids, GRACE_S)
        took = time.monotonic() - begin
    finally:
        for pid in _grandchildren(kids):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for c in kids:
            if c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait()
    print(f"stop_all took {took:.2f} s of its bound {stop_bound(GRACE_S):.1f} s")
    assert took <= stop_bound(GRACE_S)
    assert unreaped == []
    labels = [f"{c.name} ({k}, stopped={s})" for (k, s, _), c in zip(cases, kids, strict=True)]
    got = dict(zip(labels, [c.proc.returncode for c in kids], strict=True))
    assert got == dict(zip(labels, [EXPECTED[k] for k, _, _ in cases], strict=True))


def test_a_signal_while_the_launcher_polls_never_leaves_a_child_unreapable() -> None:
    """A stop signal at a random moment while the main thread polls its children (as the
    launcher's loops do): under signals_noted the loop stops at its check, and no Popen's
    waitpid lock is left held (a handler that raises inside poll() leaves it held, and that
    child is then never reaped: poll() answers None and wait() blocks for ever)."""
    saved = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    procs = [subprocess.Popen(["sleep", "120"]) for _ in range(4)]
    rng = random.Random(11)
    stops = 0
    try:
        for _ in range(200):
            with signals_noted() as check:
                timer = threading.Timer(
                    rng.uniform(0.0, 0.01), os.kill, (os.getpid(), signal.SIGTERM)
                )
                timer.start()
                try:
                    while True:
                        for p in procs:
                            p.poll()
                        check()
                except Stopped:
                    stops += 1
                timer.join()
            for sig, handler in saved.items():
                signal.signal(sig, handler)
            held = [p.pid for p in procs if p._waitpid_lock.locked()]
            assert held == [], held
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(10)
    assert stops == 200
    assert all(p.returncode == -signal.SIGKILL for p in procs)


# allowance between the launcher's stop path and its exit: noting the signal (a poll round) and
# the interpreter's own exit
EXIT_ALLOWANCE_S = 5.0


def _pids(run: subprocess.Popen[str], out: Path) -> dict[str, int]:
    found = {f"agent {i}": agent_pid(run.pid, i) for i in range(4)}
    found["monitor"] = monitor_pid(out)
    assert all(found.values()), found
    return found  # type: ignore[return-value]


@pytest.mark.parametrize(
    "case",
    ["agent-stopped", "monitor-stopped", "killed-and-stopped", "all-killed"],
)
def test_run_returns_within_its_stop_bound(tmp_path: Path, case: str) -> None:
    """``dat-runtime run`` stopped by a signal while its children are in various states: it
    exits 130 within stop_path_bound() (plus the exit allowance) and leaves nothing running."""
    out = tmp_path / case
    run = start("run", "--steps", "1000000", "--out", str(out), new_session=True)
    err = Lines(run.stderr)
    try:
        assert err.wait_for(lambda x: x.startswith("step "), 120), err.text()
        pids = _pids(run, out)
        if case == "agent-stopped":
            os.kill(pids["agent 1"], signal.SIGSTOP)
            sig, whole_group = signal.SIGTERM, False
        elif case == "monitor-stopped":
            os.kill(pids["monitor"], signal.SIGSTOP)
            sig, whole_group = signal.SIGINT, False
        elif case == "killed-and-stopped":
            os.kill(pids["agent 2"], signal.SIGKILL)
            os.kill(pids["agent 0"], signal.SIGSTOP)
            os.kill(pids["monitor"], signal.SIGSTOP)
            sig, whole_group = signal.SIGINT, True  # a terminal's Ctrl-C
        else:
            for pid in pids.values():
                os.kill(pid, signal.SIGKILL)
            sig, whole_group = signal.SIGTERM, False
        begin = time.monotonic()
        if whole_group:
            os.killpg(run.pid, sig)
        else:
            run.send_signal(sig)
        code = run.wait(timeout=stop_path_bound() + 120)
        took = time.monotonic() - begin
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
        err.until_closed(10)
    print(f"{case}: run exited {code} after {took:.2f} s (bound {stop_path_bound():.1f} s)")
    assert code == 130, err.text()
    assert took <= stop_path_bound() + EXIT_ALLOWANCE_S
    assert "not reaped" not in err.text()
    assert children(run.pid) == []
    no_children_left(out)
    if case != "all-killed":  # a monitor that was stopped still wrote what it had
        assert json.loads((out / "summary.json").read_text())["interrupted"] is True
