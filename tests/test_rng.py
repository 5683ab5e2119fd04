"""Counter-based draws (docs/design.md §3): pure functions of their counters, right statistics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from dat_runtime.core import drops, rng


@given(
    seed=st.integers(0, 2**63),
    i=st.integers(0, 10**6),
    j=st.integers(0, 10**6),
    m=st.integers(0, 2**40),
)
def test_a_draw_is_a_pure_function_of_its_coordinates(seed, i, j, m) -> None:
    k1 = drops.link_keys(seed, 0, i, j, "per-link")
    k2 = drops.link_keys(seed, 0, np.array([i, 5]), np.array([j, 6]), "per-link")[0]
    assert rng.bits(k1, m) == rng.bits(k2, np.array([m]))[0]  # scalar and batched agree
    # per-link: both ends see one draw; per-direction: the two directions are different streams
    assert drops.link_keys(seed, 0, j, i, "per-link") == k1
    if i != j:
        assert drops.link_keys(seed, 0, i, j, "per-direction") != drops.link_keys(
            seed, 0, j, i, "per-direction"
        )


@pytest.mark.parametrize("p", [0.0, 0.05, 0.5, 0.9])
@pytest.mark.parametrize("model", ["per-link", "per-direction"])
def test_drop_rate_is_inside_a_binomial_band(p: float, model: str) -> None:
    keys = drops.link_keys(11, 0, np.arange(200)[:, None], np.arange(200, 400)[None, :], model)
    delivered = np.stack([drops.delivered(keys, p, m) for m in range(25)])
    n = delivered.size
    dropped = n - delivered.sum()
    sd = np.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) <= 5 * sd
    if p == 0.0:
        assert delivered.all()


def test_drops_are_independent_across_steps_and_links() -> None:
    keys = drops.link_keys(3, 0, np.arange(400), np.arange(400) + 1000, "per-link")
    th = np.stack([drops.delivered(keys, 0.5, m) for m in range(400)]).astype(float)
    # lag-1 correlation in time and across neighbouring links is ~ N(0, 1/n)
    lag_t = np.corrcoef(th[:-1].ravel(), th[1:].ravel())[0, 1]
    lag_l = np.corrcoef(th[:, :-1].ravel(), th[:, 1:].ravel())[0, 1]
    assert abs(lag_t) < 5 / np.sqrt(th.size) and abs(lag_l) < 5 / np.sqrt(th.size)


def test_threshold_comparison_equals_the_uniform_comparison() -> None:
    keys = rng.stream_key(5, 0, 1, np.arange(50_000))
    for p in (0.0, 1e-9, 0.123456789, 0.5, 0.999):
        assert np.array_equal(drops.delivered(keys, p, 7), rng.uniform(keys, 7) >= p)


def test_normal_pairs_are_standard_and_independent() -> None:
    keys = rng.stream_key(9, 0, rng.Channel.NOISE, np.arange(100_000))
    a, b = rng.normal_pair(keys, 3)
    for x in (a, b):
        assert stats.kstest(x, "norm").pvalue > 1e-4
    assert abs(np.corrcoef(a, b)[0, 1]) < 5 / np.sqrt(a.size)
    c, _ = rng.normal_pair(keys, 4)
    assert abs(np.corrcoef(a, c)[0, 1]) < 5 / np.sqrt(a.size)


@given(seed=st.integers(0, 2**63), agent=st.integers(0, 10**6), step=st.integers(0, 2**40))
def test_scalar_draws_equal_the_vectorised_ones(seed: int, agent: int, step: int) -> None:
    key = rng.stream_key(seed, 0, rng.Channel.NOISE, np.array([agent, agent + 1]))
    assert rng.bits_int(int(key[0]), step) == int(rng.bits(key, step)[0])
    a, b = rng.normal_pair(key, step)
    x, y = rng.normal_pair_int(int(key[0]), step)
    assert x == pytest.approx(a[0], rel=1e-15, abs=1e-15)
    assert y == pytest.approx(b[0], rel=1e-15, abs=1e-15)


def test_step_table_rows_are_the_function_of_their_step() -> None:
    """Chunked per-step rows: the same values at any step, in any order, across chunk edges."""
    made = []

    def make(steps: np.ndarray) -> list[tuple[int, int]]:
        made.append(int(steps[0]))
        return [(int(s), int(rng.bits_int(7, int(s)))) for s in steps]

    table = rng.StepTable(make, chunk=5)
    for m in [0, 1, 4, 5, 9, 3, 12, 11, 10, 100, 2**40]:
        assert table[m] == (m, rng.bits_int(7, m))
    assert made == [0, 5, 3, 12, 11, 10, 100, 2**40]  # a chunk is made only when left
    with pytest.raises(IndexError):
        table[-1]
    with pytest.raises(ValueError):
        rng.StepTable(make, chunk=0)
