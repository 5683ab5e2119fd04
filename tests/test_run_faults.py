"""``dat-runtime run`` with the shim's latency and bursts equals ``simulate --trials 1``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dat_runtime.sim import simulate

from .conftest import paper
from .helpers import cli, trace

BURST = "network.burst={p_good_to_bad=0.1, p_bad_to_good=0.3, loss_good=0.05, loss_bad=0.9}"


@pytest.mark.parametrize(
    "sets",
    [
        ("network.drop_model='per-link'", "network.latency=2", BURST),
        ("network.drop_model='per-direction'", "network.latency=3", BURST),
    ],
)
def test_lockstep_run_with_latency_and_bursts_equals_the_simulator(
    tmp_path: Path, sets: tuple[str, ...]
) -> None:
    out = tmp_path / "run"
    steps, seed = 300, 17
    sets_args = [a for s in sets for a in ("--set", s)]
    res = cli("run", "--steps", str(steps), "--seed", str(seed), *sets_args, "--out", str(out))
    assert res.returncode == 0, res.stderr
    got = trace(out)
    params = paper(*sets)
    sim = simulate(params, trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(got["x"].reshape(steps, 4), sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r"].reshape(steps, 4), sim.r[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got["r_hat"].reshape(steps, 4), sim.r_hat[:, 0], atol=1e-9, rtol=0)
    # the faults matter: without them the simulator's trace is another one
    plain = simulate(paper(sets[0]), trials=1, steps=steps, seed=seed)
    assert np.abs(plain.x[:, 0] - sim.x[:, 0]).max() > 1e-3
