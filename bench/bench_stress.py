"""Stress figures: each fault, recovery, security and multi-host test K times beside two busy loops.

Every test (a pytest node id) runs K times, one run at a time, each as its own ``python -m pytest``
subprocess, while two busy loops (``while True: pass`` processes this script starts and stops)
keep the machine's cores loaded.  Printed: per test, how many of the K runs passed, failed or were
skipped, and for each failure the first error line of its run (the whole output of a failed run
is kept with ``--keep DIR``).  Not a CI job: K = 50 over these tests takes hours.

    python bench/bench_stress.py            # every test of the default files, K = 50
    python bench/bench_stress.py -k 2       # a quick look
    python bench/bench_stress.py -k 10 \
        tests/test_faults.py::test_router_restart_lockstep_run_resumes

The multi-host tests make network namespaces and are skipped unless run as root.  Each run is
bounded by ``--run-timeout`` seconds (its process group is killed then, and it counts as failed).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["DEFAULT_FILES", "Tally", "busy_loops", "collect", "main", "run_once"]

DEFAULT_FILES = (
    "tests/test_faults.py",
    "tests/test_fault_plans_run.py",
    "tests/test_recovery.py",
    "tests/test_security.py",
    "tests/test_rogue.py",
    "tests/test_multihost.py",
)
_SUMMARY = re.compile(r"(\d+) (passed|failed|skipped|error|errors)\b")


@dataclass
class Tally:
    """The outcomes of one test's runs."""

    node: str
    passed: int = 0
    failed: int = 0
    skipped: int = 0
    causes: list[str] = field(default_factory=list)  # the first error line of each failure

    def row(self, k: int) -> str:
        counts = f"{self.passed:>3}/{k:<3} {self.failed:>3} failed {self.skipped:>3} skipped"
        return f"{counts}  {self.node}"


def collect(targets: Sequence[str]) -> list[str]:
    """The node ids of the tests in ``targets`` (files or node ids), as pytest collects them."""
    cmd = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"]
    out = subprocess.run(
        [*cmd, *targets],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    nodes = [line for line in out.stdout.splitlines() if "::" in line and " " not in line]
    if not nodes:
        raise SystemExit(f"no tests collected from {list(targets)}:\n{out.stdout}{out.stderr}")
    return nodes


@contextmanager
def busy_loops(count: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``count`` processes that spin a core each, killed and reaped on exit."""
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield loops
    finally:
        for p in loops:
            p.kill()
        for p in loops:
            p.wait()


def run_once(node: str, timeout: float) -> tuple[str, str]:
    """Run one test once: ("passed" | "failed" | "skipped", its output)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", node],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group: a timeout kills the test's children too
    )
    try:
        output, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        output, _ = p.communicate()
        return "failed", f"{output}\n(timed out after {timeout:.0f} s)"
    counts = {word: int(num) for num, word in _SUMMARY.findall(output)}
    if p.returncode == 0 and counts.get("passed", 0) >= 1:
        return "passed", output
    if p.returncode == 0 and counts.get("skipped", 0) >= 1:
        return "skipped", output
    return "failed", output


def _cause(output: str) -> str:
    """The first error line of a failed run's output."""
    for line in output.splitlines():
        if line.startswith("E ") or "timed out after" in line:
            return line[:160]
    lines = [line for line in output.splitlines() if line.strip()]
    return lines[-1][:160] if lines else "(no output)"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("targets", nargs="*", help="test files or node ids (default: the fault files)")
    ap.add_argument("-k", "--runs", type=int, default=50, help="runs per test (default 50)")
    ap.add_argument("--busy", type=int, default=2, help="busy loops beside the tests (default 2)")
    ap.add_argument("--run-timeout", type=float, default=900.0, help="seconds per run")
    ap.add_argument("--keep", type=Path, help="write each failed run's output into this directory")
    a = ap.parse_args(argv)
    if a.runs < 1 or a.busy < 0 or a.run_timeout <= 0:
        ap.error("--runs must be >= 1, --busy >= 0 and --run-timeout > 0")
    nodes = collect(a.targets or DEFAULT_FILES)
    print(f"{len(nodes)} tests, {a.runs} runs each, beside {a.busy} busy loops", flush=True)
    if a.keep:
        a.keep.mkdir(parents=True, exist_ok=True)
    tallies = []
    started = time.monotonic()
    with busy_loops(a.busy):
        for node in nodes:
            tally = Tally(node)
            for run in range(a.runs):
                outcome, output = run_once(node, a.run_timeout)
                setattr(tally, outcome, getattr(tally, outcome) + 1)
                if outcome == "failed":
                    tally.causes.append(f"run {run + 1}: {_cause(output)}")
                    if a.keep:
                        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", node)
                        (a.keep / f"{name}.{run + 1}.log").write_text(output)
            tallies.append(tally)
            print(tally.row(a.runs), flush=True)
            for cause in tally.causes:
                print(f"        {cause}", flush=True)
    minutes = (time.monotonic() - started) / 60
    ok = sum(t.failed == 0 for t in tallies)
    print(f"{ok} of {len(tallies)} tests passed every run ({minutes:.1f} min)", flush=True)
    return 0 if ok == len(tallies) else 1


if __name__ == "__main__":
    raise SystemExit(main())
