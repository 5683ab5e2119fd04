"""The simulator's latency d and Gilbert–Elliott bursts equal the fault shim's, step for step.

The reference is the real agent loop: one :class:`AgentCore` per agent behind a
:class:`FaultShim` (latency, bursts) over the in-process transport, in lockstep threads.  The
simulator's two engines must reproduce its trace; trials split over calls must give the same bits.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dat_runtime import config
from dat_runtime.errors import ConfigError
from dat_runtime.sim import simulate

from .conftest import paper
from .helpers import inprocess_run

BURST = "network.burst={p_good_to_bad=0.1, p_bad_to_good=0.3, loss_good=0.05, loss_bad=0.9}"


CASES = [
    ("per-link", "network.latency=3", None),
    ("per-direction", "network.latency=2", BURST),
    ("per-link", "network.latency=0", BURST),
    ("per-direction", "network.latency=1", None),
]


@pytest.mark.parametrize(("model", "latency", "burst"), CASES)
@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_simulator_equals_the_agent_loop_over_the_shim(
    model: str, latency: str, burst: str | None, engine: str
) -> None:
    sets = [f"network.drop_model='{model}'", "network.drop_prob=0.3", latency]
    params = paper(*sets, *([burst] if burst else []))
    steps, seed = 120, 11
    asm, _ = inprocess_run(params, steps, seed, telemetry_every=5)
    assert asm.done()
    sim = simulate(params, trials=1, steps=steps, seed=seed, all_stages=True, engine=engine)
    np.testing.assert_allclose(asm.stages, sim.stages[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(asm.r_hat, sim.r_hat[:, 0], atol=1e-9, rtol=0)
    # the fault changes the run: the same seed without it gives another trace
    plain = simulate(paper(f"network.drop_model='{model}'", "network.drop_prob=0.3"), trials=1,
                     steps=steps, seed=seed, engine=engine)  # fmt: skip
    assert np.abs(plain.x[:, 0] - sim.x[:, 0]).max() > 1e-3


@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_engines_agree_with_latency_and_bursts(model: str) -> None:
    params = paper(f"network.drop_model='{model}'", "network.latency=4", BURST,
                   "algorithm.tau=2")  # fmt: skip
    a = simulate(params, trials=7, steps=200, seed=3, engine="numba", all_stages=True)
    b = simulate(params, trials=7, steps=200, seed=3, engine="numpy", all_stages=True)
    np.testing.assert_allclose(a.stages, b.stages, atol=1e-12, rtol=0)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_trials_split_over_calls_give_the_same_bits(engine: str) -> None:
    params = paper("network.latency=2", BURST)
    whole = simulate(params, trials=9, steps=150, seed=5, engine=engine)
    parts = [
        simulate(params, trials=b - a, steps=150, seed=5, engine=engine, first_trial=a)
        for a, b in [(0, 4), (4, 5), (5, 9)]
    ]
    for name in ("x", "r", "r_hat"):
        joined = np.concatenate([getattr(p, name) for p in parts], axis=1)
        assert np.array_equal(joined, getattr(whole, name)), name
    assert np.array_equal(np.concatenate([p.final_x for p in parts]), whole.final_x)


def test_old_runtime_keys_still_work_with_a_warning() -> None:
    with pytest.warns(FutureWarning, match=r"runtime.latency is deprecated: use network.latency"):
        cfg = config.load(None, ["runtime.latency=3"])
    assert cfg.network.latency == 3
    with pytest.warns(FutureWarning, match="network.burst"):
        cfg = config.load(None, ["runtime.burst={p_good_to_bad=0.1, p_bad_to_good=0.5}"])
    assert cfg.network.burst is not None and cfg.network.burst.p_bad_to_good == 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ConfigError, match=r"runtime\.latency: moved to network\.latency"):
            config.load(None, ["runtime.latency=3", "network.latency=2"])
    params = config.resolve(config.load(None, ["network.latency=2", BURST]))
    assert params.latency == 2 and params.burst == (0.1, 0.3, 0.05, 0.9)
