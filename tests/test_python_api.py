"""The Python API: the package's names, and docs/python-api.md's example run as it stands."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

import dat_runtime as dat

from .conftest import paper

DOC = Path(__file__).resolve().parent.parent / "docs" / "python-api.md"


def test_importing_the_package_loads_no_api_module() -> None:
    code = ("import sys, dat_runtime; print(sorted(m for m in ('dat_runtime.api', 'pandas', "
            "'distributed', 'dat_runtime.sweeps') if m in sys.modules))")  # fmt: skip
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.stdout.strip() == "[]", res.stdout + res.stderr


def test_simulate_and_theory_are_the_simulator_and_the_theory() -> None:
    from dat_runtime.core import theory
    from dat_runtime.sim import simulate

    sim = dat.simulate(sets=["network.latency=1"], trials=4, steps=50, seed=2)
    ref = simulate(paper("network.latency=1"), trials=4, steps=50, seed=2)
    assert np.array_equal(sim.x, ref.x) and np.array_equal(sim.r_hat, ref.r_hat)
    t = sim.trace()
    assert list(t.columns) == ["trial", "step", "agent", "x", "r", "r_hat"]
    assert t[(t.trial == 3) & (t.step == 49)]["x"].tolist() == ref.x[49, 3].tolist()
    report = dat.theory(sets=["algorithm.epsilon=0.75"], stages=[1, 10])
    assert not report.admissible and "algorithm.epsilon" in report.violations[0]
    p = paper("algorithm.epsilon=0.75", allow_inadmissible=True)
    th = theory.analyse(p)
    assert report.bound == [theory.bound(th, p.r_star, n) for n in (1, 10)]


def test_the_documented_example_runs(tmp_path: Path) -> None:
    text = DOC.read_text()
    code = re.search(r"<!-- example:start -->\n```python\n(.*?)```\n<!-- example:end -->", text,
                     re.S).group(1)  # fmt: skip
    script = tmp_path / "example.py"
    script.write_text(code)
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "admissible: True" in res.stdout
    assert "refused: algorithm.epsilon = 0.75 is outside" in res.stdout
    assert dat.read_sweep(tmp_path / "results" / "api-sweep")["status"].tolist().count("done") == 2
    summary = dat.read_summary(tmp_path / "results" / "api-simulate")
    assert summary["trials"] == 50 and summary["config"]["network"]["drop_prob"] == 0.3
