"""The vectorised simulator: equal to the per-agent core, and the paper's claims measured on it."""

from __future__ import annotations

import numpy as np
import pytest

from dat_runtime.core import theory
from dat_runtime.core.network import run_network
from dat_runtime.core.params import Mode
from dat_runtime.sim import simulate

from .conftest import EXACT, paper


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("model", ["per-link", "per-direction"])
@pytest.mark.parametrize("mode", [Mode.FULL, Mode.NO_KF])
def test_simulator_equals_per_agent_core(model: str, mode: Mode, engine: str) -> None:
    """Same seed, same trace: filterpy agents with per-receiver θ vs the batched simulator."""
    params = paper(f"network.drop_model='{model}'", "init.x=[0.5, -1, 2, 0]", "init.r_pred=1.0")
    ref = run_network(params, 300, seed=42, mode=mode, all_stages=True)
    # trial 0 of a multi-trial batch is the same run
    sim = simulate(params, trials=3, steps=300, seed=42, mode=mode, all_stages=True, engine=engine)
    np.testing.assert_allclose(sim.stages[:, 0], ref.stages, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.x[:, 0], ref.x, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.r[:, 0], ref.r, atol=1e-12, rtol=0)
    np.testing.assert_allclose(sim.r_hat[:, 0], ref.r_hat, atol=1e-9, rtol=0)
    # and the other trials are different realisations
    assert np.abs(sim.x[:, 1] - sim.x[:, 0]).max() > 1e-3


@pytest.mark.parametrize("engine", ["numba", "numpy"])
@pytest.mark.parametrize("tau", [0, 1])
def test_simulator_equals_core_with_short_delays_and_inputs(tau: int, engine: str) -> None:
    params = paper(
        f"algorithm.tau={tau}",
        "graph={kind='ring', agents=6}",
        "reference.initial=[1,2,3,4,5,6]",
        "reference.input={kind='piecewise', segments=[{start=3, stop=40, value=0.1}]}",
    )
    ref = run_network(params, 120, seed=5)
    sim = simulate(params, trials=1, steps=120, seed=5, engine=engine)
    np.testing.assert_allclose(sim.x[:, 0], ref.x, atol=1e-9, rtol=0)


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_compiled_and_numpy_engines_agree_on_a_random_graph(mode: Mode, model: str) -> None:
    """Two independent implementations of the step: every record, every trial, to rounding.

    An Erdős–Rényi graph, an input window and 5
    trials, so rows of different trials and agents of different degrees meet in one batch.  The
    divergent modes (naive, no-predictor with τ = 5) are compared relative to their size.
    """
    params = paper(
        "graph={kind='erdos-renyi', agents=30, prob=0.2, seed=3}",
        "reference.initial={kind='uniform', low=0.0, high=10.0, seed=1}",
        f"network.drop_model='{model}'",
        "algorithm.epsilon=0.05",
        "reference.input={kind='piecewise', segments=[{start=2, stop=30, value=0.2}]}",
        "algorithm.allow_inadmissible=true",
    )
    runs = [
        simulate(params, trials=5, steps=150, seed=9, mode=mode, all_stages=True, engine=e)
        for e in ("numba", "numpy")
    ]
    for name in ("stages", "x", "r", "r_hat"):
        a, b = (getattr(run, name) for run in runs)
        scale = max(1.0, float(np.abs(b).max()))
        assert np.abs(a - b).max() <= 1e-12 * scale, name


def test_compiled_engine_gives_the_same_bits_on_one_thread_or_all(monkeypatch) -> None:
    """Each row is computed alone, so splitting the rows over threads changes no bit; small
    problems run on one thread, large ones on numba's count; and the caller's count is kept."""
    numba = pytest.importorskip("numba")
    from dat_runtime import sim

    params = paper(
        "graph={kind='erdos-renyi', agents=30, prob=0.2, seed=3}",
        "reference.initial={kind='uniform', low=0.0, high=10.0, seed=1}",
        "algorithm.epsilon=0.05",
        "reference.input={kind='piecewise', segments=[{start=2, stop=30, value=0.2}]}",
        "algorithm.allow_inadmissible=true",
    )
    before = numba.get_num_threads()
    runs = []
    for start in (0, 10**9):  # every problem split over the threads, then none
        monkeypatch.setattr(sim, "_PARALLEL_FROM", start)
        runs.append(simulate(params, trials=5, steps=150, seed=9, all_stages=True, engine="numba"))
        assert numba.get_num_threads() == before
    for name in ("stages", "x", "r", "r_hat"):
        assert np.array_equal(getattr(runs[0], name), getattr(runs[1], name)), name
    monkeypatch.undo()

    def threads(trials: int) -> int:
        st = sim._State(params, trials, 0, Mode.FULL)
        return sim._NumbaEngine(params, trials, 0, st).threads

    assert threads(1) == 1  # 30 rows × 10 stages
    assert threads(10) == before  # 300 rows × 10 stages ≥ _PARALLEL_FROM


def test_no_drops_no_noise_converges_to_lemma4_to_1e_9() -> None:
    params = paper(*EXACT)
    x_star = theory.lemma4(params)
    res = simulate(params, trials=1, steps=400, seed=0, record=False)
    np.testing.assert_allclose(res.final_x[0].T, x_star, atol=1e-9, rtol=0)


def test_wrong_initial_values_do_not_change_the_limit() -> None:
    """No integral action: any x(0), x̂(0|−1), r̂(0|−1), r̂(0) leads to the same state (same draws)."""
    base = paper()
    per_stage = [[50.0] * 10, [-3.0] * 10, [7.0] * 10, [0.0] * 10]
    wrong = paper(
        f"init.x={per_stage}", "init.x_hat=-20.0", "init.r_pred=9.0", "init.r_hat=[4, -4, 10, 1]"
    )
    a = simulate(base, trials=4, steps=800, seed=3, record=False).final_x
    b = simulate(wrong, trials=4, steps=800, seed=3, record=False).final_x
    # every trial, every stage: the initial difference has died out
    np.testing.assert_allclose(a, b, atol=1e-9, rtol=0)
    # and in the exact (noise-free) setting both reach lem4
    exact_wrong = paper(*EXACT, "init.x=5.0", "init.x_hat=-2.0", "init.r_pred=3.0")
    res = simulate(exact_wrong, trials=1, steps=400, seed=0, record=False)
    np.testing.assert_allclose(res.final_x[0].T, theory.lemma4(exact_wrong), atol=1e-9, rtol=0)


def test_monte_carlo_mean_with_drops_is_within_4_se_of_lemma4() -> None:
    params = paper()  # p_ij = 0.5, noisy references, τ = 5, n = 10
    m = 400
    res = simulate(params, trials=m, steps=600, seed=11, record=False)
    x_n = res.final_x[:, :, -1]  # (M, N)
    se = x_n.std(axis=0, ddof=1) / np.sqrt(m)
    z = np.abs(x_n.mean(axis=0) - theory.lemma4(params)[-1]) / se
    assert z.max() < 4, z


@pytest.mark.parametrize("stages", [1, 10, 100])
def test_stationary_error_is_under_the_bound(stages: int) -> None:
    params = paper(f"algorithm.stages={stages}")
    th = theory.analyse(params)
    m = 300
    res = simulate(params, trials=m, steps=700, seed=2)
    err = res.x[-1] - res.r[-1].mean(axis=1, keepdims=True)  # (M, N)
    mean_err = err.mean(axis=0)
    eom = np.linalg.norm(mean_err)
    se = (err @ (mean_err / eom)).std(ddof=1) / np.sqrt(m)
    assert eom <= theory.bound(th, params.r_star, stages) + 4 * se
    # and it is where lem4 puts it
    lem4_err = np.linalg.norm(params.r_star.mean() - theory.lemma4(params)[-1])
    assert abs(eom - lem4_err) < 4 * se + 1e-3


def test_stationary_error_decreases_with_stages() -> None:
    errs = []
    for stages in (1, 10, 100):
        params = paper(*EXACT[:1], f"algorithm.stages={stages}")  # drops off, noise on
        res = simulate(params, trials=200, steps=700, seed=4, record=False)
        errs.append(np.linalg.norm(res.final_x[:, :, -1].mean(axis=0) - params.r_star.mean()))
    assert errs[0] > errs[1] > errs[2]


def test_naive_diverges_with_the_paper_delay_and_converges_without_it() -> None:
    params = paper("algorithm.stages=10")
    diverged = simulate(params, trials=20, steps=400, seed=1, mode=Mode.NAIVE, record=False)
    assert np.abs(diverged.final_x).max() > 1e6
    no_pred = simulate(params, trials=20, steps=400, seed=1, mode=Mode.NO_PREDICTOR, record=False)
    assert np.abs(no_pred.final_x).max() > 1e6
    params0 = paper("algorithm.tau=0")
    m = 400
    ok = simulate(params0, trials=m, steps=600, seed=1, mode=Mode.NAIVE, record=False)
    x_n = ok.final_x[:, :, -1]
    z = np.abs(x_n.mean(axis=0) - theory.lemma4(params0)[-1]) / (
        x_n.std(axis=0, ddof=1) / np.sqrt(m)
    )
    assert np.abs(ok.final_x).max() < 50 and z.max() < 4


def test_no_kf_ablation_converges_in_mean() -> None:
    params = paper()
    m = 400
    res = simulate(params, trials=m, steps=600, seed=8, mode=Mode.NO_KF, record=False)
    x_n = res.final_x[:, :, -1]
    z = np.abs(x_n.mean(axis=0) - theory.lemma4(params)[-1]) / (
        x_n.std(axis=0, ddof=1) / np.sqrt(m)
    )
    assert z.max() < 4


def _sparse_classes(cls: type) -> list[type]:
    return [cls] + [c for sub in cls.__subclasses__() for c in _sparse_classes(sub)]


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_large_sparse_graph_runs_without_dense_matrices(
    monkeypatch: pytest.MonkeyPatch, engine: str
) -> None:
    """3,000 agents: no sparse matrix is ever made dense (every densifying method raises), and
    the peak of what Python and numpy allocate stays under a third of one dense 3000×3000
    matrix of float64 (72 MB)."""
    import tracemalloc

    import scipy.sparse as sp

    n = 3000
    params = paper(
        f"graph={{kind='geometric', agents={n}, radius=0.04, seed=1}}",
        "algorithm.epsilon=0.01",
        "reference.input={kind='zero'}",
        "reference.initial=1.0",
        "algorithm.stages=3",
    )
    simulate(params, trials=2, steps=2, seed=0, engine=engine)  # compiled and imported first

    def dense(*_args, **_kwargs):
        raise AssertionError("a sparse matrix was made dense")

    for cls in _sparse_classes(sp._base._spbase):
        for name in ("toarray", "todense", "A"):
            if name in vars(cls):
                monkeypatch.setattr(cls, name, dense)
    tracemalloc.start()
    try:
        res = simulate(params, trials=2, steps=20, seed=0, engine=engine)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert res.x.shape == (20, 2, n) and np.isfinite(res.x).all()
    print(f"{engine}: peak {peak / 1e6:.1f} MB")
    assert peak < n * n * 8 / 3, f"peak {peak / 1e6:.1f} MB"


@pytest.mark.parametrize("mode", [Mode.NAIVE, Mode.NO_PREDICTOR])
def test_simulator_equals_core_in_the_diverging_modes(mode: Mode) -> None:
    """Same equations in the baselines too (relative tolerance: the values grow geometrically)."""
    params = paper("network.drop_model='per-direction'")
    ref = run_network(params, 120, seed=6, mode=mode, all_stages=True)
    sim = simulate(params, trials=1, steps=120, seed=6, mode=mode, all_stages=True)
    assert np.abs(ref.stages).max() > 1e3  # it does diverge
    np.testing.assert_allclose(sim.stages[:, 0], ref.stages, rtol=1e-9, atol=1e-9)


def test_stationary_error_decreases_with_stages_under_drops() -> None:
    """The paper example as it is (p = 0.5, noisy references): n = 1, 10, 100."""
    errs = []
    for stages in (1, 10, 100):
        params = paper(f"algorithm.stages={stages}")
        m = 300
        res = simulate(params, trials=m, steps=700, seed=9)
        err = res.x[-1] - res.r[-1].mean(axis=1, keepdims=True)
        mean = err.mean(axis=0)
        se = (err @ (mean / np.linalg.norm(mean))).std(ddof=1) / np.sqrt(m)
        errs.append((np.linalg.norm(mean), se))
    (e1, s1), (e10, s10), (e100, _) = errs
    assert e1 - 4 * s1 > e10 + 4 * s10 and e10 - 4 * s10 > e100
