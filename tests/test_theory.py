"""Theory: the expected Laplacian (eq3-3, lem3), admissible gains, lem4 and theor:conv."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dat_runtime.core import graph, theory

from .conftest import paper


def test_paper_example_reference_numbers() -> None:
    """docs/design.md §5: L̄ = 0.5 L_path, λ2 = 1 − cos(π/4), d̄_max = 1, α/β ≈ 0.9318."""
    params = paper()
    th = theory.analyse(params)
    assert th.lambda2 == pytest.approx(1 - np.cos(np.pi / 4), rel=1e-12)
    assert th.d_max == 1.0
    assert th.eps_max == 0.5
    assert th.alpha_max == pytest.approx(1 - 0.125)
    assert th.ratio == pytest.approx(0.5 / (0.5 + 0.125 * (1 - np.cos(np.pi / 4))), rel=1e-12)
    assert round(th.ratio, 4) == 0.9318
    np.testing.assert_allclose(params.r_star, [2.0, 1.0, 5.0, 2.0], rtol=1e-12)


def _enumerated_expected_laplacian(edges: np.ndarray, n: int, p: np.ndarray) -> np.ndarray:
    """L̄ = Σ_m P(G̃ = G_m) L_m over all 2^|E| realisations (eq3-3) — independent of the code."""
    total = np.zeros((n, n))
    for theta in itertools.product([0, 1], repeat=len(edges)):
        prob = np.prod([(1 - pe) if t else pe for t, pe in zip(theta, p, strict=True)])
        lap = np.zeros((n, n))
        for (i, j), t in zip(edges, theta, strict=True):
            if t:
                lap[i, i] += 1
                lap[j, j] += 1
                lap[i, j] -= 1
                lap[j, i] -= 1
        total += prob * lap
    return total


@settings(max_examples=30, deadline=None)
@given(n=st.integers(2, 6), data=st.data())
def test_expected_laplacian_equals_enumeration_over_realisations(n: int, data) -> None:
    pairs = list(itertools.combinations(range(n), 2))
    # any number of edges up to 9 (2^9 realisations to enumerate), each count as likely
    k = data.draw(st.integers(1, min(9, len(pairs))))
    chosen = data.draw(st.sets(st.sampled_from(pairs), min_size=k, max_size=k))
    edges = np.array(sorted(chosen), dtype=np.int64)
    p = np.array(data.draw(st.lists(st.floats(0, 0.99), min_size=len(edges), max_size=len(edges))))
    lap = graph.expected_laplacian(edges, n, p).toarray()
    np.testing.assert_allclose(lap, _enumerated_expected_laplacian(edges, n, p), atol=1e-12)


def test_paper_realisations_fig_6_2() -> None:
    """The 8 Laplacians L_1..L_8 of Fig. 6-2, each with probability 1/8, average to L̄."""
    l1 = np.array([[1, -1, 0, 0], [-1, 2, -1, 0], [0, -1, 2, -1], [0, 0, -1, 1]], dtype=float)
    params = paper()
    lap = graph.expected_laplacian(params.edges, 4, params.drop_prob).toarray()
    np.testing.assert_allclose(lap, 0.5 * l1, atol=1e-15)


def test_lemma4_matches_dense_matrix_power() -> None:
    params = paper("algorithm.stages=25")
    lap = graph.expected_laplacian(params.edges, 4, params.drop_prob).toarray()
    a = params.alpha * np.eye(4) + params.eps * lap
    x = theory.lemma4(params)
    for p in (1, 7, 25):
        expected = np.linalg.matrix_power(np.linalg.inv(a), p) @ (params.alpha**p * params.r_star)
        np.testing.assert_allclose(x[p - 1], expected, rtol=1e-12)
    # the average is preserved at every stage (1ᵀ L̄ = 0)
    np.testing.assert_allclose(x.mean(axis=1), params.r_star.mean(), rtol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    n_agents=st.integers(3, 12),
    seed=st.integers(0, 10_000),
    stages=st.integers(1, 60),
    p=st.floats(0, 0.9),
    r=st.lists(st.floats(-10, 10), min_size=12, max_size=12),
)
def test_theorem_bound_holds_on_random_graphs(n_agents, seed, stages, p, r) -> None:
    """theor:conv: ‖r̄* 1 − x^{n,*}‖ ≤ (α/β)^n ‖r̃*‖ for any connected graph and admissible gains."""
    edges = graph.geometric(n_agents, 0.6, seed)
    assume(graph.is_connected(edges, n_agents))
    d_max = graph.expected_degrees(edges, n_agents, np.full(len(edges), p)).max()
    eps = 0.9 / (2 * d_max)
    params = paper(
        f"graph={{kind='edges', agents={n_agents}, edges={edges.tolist()}}}",
        f"network.drop_prob={p}",
        f"algorithm.epsilon={eps}",
        f"algorithm.alpha={0.9 * (1 - eps * d_max)}",
        f"algorithm.stages={stages}",
        "reference.input={kind='zero'}",
        f"reference.initial={r[:n_agents]}",
    )
    th = theory.analyse(params)
    x_n = theory.lemma4(params)[-1]
    err = np.linalg.norm(params.r_star.mean() - x_n)
    assert err <= theory.bound(th, params.r_star, stages) * (1 + 1e-9) + 1e-12


def test_bound_and_lemma4_error_decrease_with_stages() -> None:
    params = paper("algorithm.stages=100")
    th = theory.analyse(params)
    x = theory.lemma4(params)
    errs = [np.linalg.norm(params.r_star.mean() - x[n - 1]) for n in (1, 10, 100)]
    bounds = [theory.bound(th, params.r_star, n) for n in (1, 10, 100)]
    assert errs[0] > errs[1] > errs[2]
    assert bounds[0] > bounds[1] > bounds[2]
    assert all(e <= b for e, b in zip(errs, bounds, strict=True))


def test_rate_is_the_spectral_radius_of_eq5_15() -> None:
    params = paper("algorithm.k_x=0.2", "algorithm.k_r=0.7")
    th = theory.analyse(params)
    lap = graph.expected_laplacian(params.edges, 4, params.drop_prob).toarray()
    n = 4
    big_m = np.block(
        [
            [
                (1 - params.alpha) * np.eye(n) - params.eps * lap,
                params.alpha * np.eye(n) + params.eps * lap,
                -params.alpha * np.eye(n),
            ],
            [np.zeros((n, n)), (1 - params.k_x) * np.eye(n), np.zeros((n, n))],
            [np.zeros((n, n)), np.zeros((n, n)), (1 - params.k_r) * np.eye(n)],
        ]
    )
    assert th.rate == pytest.approx(np.abs(np.linalg.eigvals(big_m)).max(), rel=1e-12)


def test_sparse_lambda2_agrees_with_dense_on_a_large_graph() -> None:
    edges = graph.grid(50, 50)  # 2,500 agents: the sparse path
    lap = graph.expected_laplacian(edges, 2500, np.full(len(edges), 0.25))
    # λ2 of a 50×50 grid Laplacian, scaled by 1 − p: 2 (1 − cos(π/50)) · 0.75
    assert graph.algebraic_connectivity(lap) == pytest.approx(
        0.75 * 2 * (1 - np.cos(np.pi / 50)), rel=1e-8
    )


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 40), prob=st.floats(0.01, 0.5), seed=st.integers(0, 10_000))
def test_connectivity_agrees_with_scipy(n: int, prob: float, seed: int) -> None:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    edges = graph.erdos_renyi(n, prob, seed)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    assert graph.is_connected(edges, n) == (connected_components(adj, directed=False)[0] == 1)
