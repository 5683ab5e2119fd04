"""eq4-4: the numpy Kalman step against filterpy, and the closed-form steady state."""

from __future__ import annotations

import numpy as np
import pytest

from dat_runtime.core.kalman import ScalarKalman, kalman_step, steady_state


def test_vectorised_step_equals_filterpy_step_by_step() -> None:
    rng = np.random.default_rng(1)
    n_agents, steps = 5, 3000
    h = rng.uniform(0.5, 2.0, n_agents)
    phi = rng.uniform(0.001, 0.1, n_agents)
    psi = rng.uniform(0.1, 2.0, n_agents)
    r_hat, p = rng.normal(size=n_agents), rng.uniform(0, 5, n_agents)
    filters = [ScalarKalman(r_hat[i], p[i], h[i], phi[i], psi[i]) for i in range(n_agents)]
    for _ in range(steps):
        v, z = rng.normal(size=n_agents) * 0.1, rng.normal(size=n_agents) * 3
        r_hat, p, gain = kalman_step(r_hat, p, v, z, phi, psi, h)
        for i, f in enumerate(filters):
            f.step(v[i], z[i])
            assert f.r_hat == pytest.approx(r_hat[i], rel=1e-12, abs=1e-12)
            assert f.p == pytest.approx(p[i], rel=1e-12, abs=1e-15)
            assert f.gain == pytest.approx(gain[i], rel=1e-12)


@pytest.mark.parametrize(("phi", "psi", "h"), [(0.01, 1.0, 1.0), (0.5, 0.2, 2.0), (1e-3, 2.0, 0.5)])
def test_gain_converges_to_closed_form(phi: float, psi: float, h: float) -> None:
    r_hat, p = np.zeros(1), np.array([7.0])
    for _ in range(5000):
        r_hat, p, gain = kalman_step(r_hat, p, np.zeros(1), np.zeros(1), phi, psi, h)
    p_prior, k_inf = steady_state(phi, psi, h)
    assert gain[0] == pytest.approx(k_inf, rel=1e-10)
    # the closed form is a fixed point of eq4-4:b–e
    assert (1 - k_inf * h) * p_prior + phi == pytest.approx(p_prior, rel=1e-12)
    assert k_inf == pytest.approx(h * p_prior / (h * h * p_prior + psi), rel=1e-12)


def test_paper_noise_levels_give_the_known_gain() -> None:
    # φ = 0.01, ψ = 1, h = 1: p⁻∞ = (0.01 + √(0.0001 + 0.04)) / 2
    p_prior, k_inf = steady_state(0.01, 1.0, 1.0)
    assert p_prior == pytest.approx((0.01 + np.sqrt(0.0401)) / 2, rel=1e-14)
    assert k_inf == pytest.approx(p_prior / (p_prior + 1.0), rel=1e-14)


def test_estimate_is_unbiased_on_simulated_references() -> None:
    """lem2 / eq5-1: E[r̂(k) − r(k)] → 0 (Monte Carlo over 4,000 independent references)."""
    from dat_runtime.core.reference import ReferenceModel

    m = 4000
    ref = ReferenceModel(
        3,
        np.arange(m),
        np.zeros(m, dtype=np.int64),
        np.full(m, 2.0),
        np.ones(m),
        np.full(m, 0.01),
        np.ones(m),
    )
    r_hat, p = np.zeros(m), np.ones(m)
    for k in range(300):
        noise = ref.noise(k)
        z = ref.measure(k, noise)
        if k:
            r_hat, p, _ = kalman_step(r_hat, p, np.zeros(m), z, 0.01, 1.0, 1.0)
        err = r_hat - ref.r  # r̂(k) − r(k)
        ref.advance(k, np.zeros(m), noise)
    assert abs(err.mean()) < 4 * err.std() / np.sqrt(m)
    # and the spread is the filter's own steady-state posterior variance p∞ = (1 − k∞) p⁻∞
    p_prior, k_inf = steady_state(0.01, 1.0, 1.0)
    assert err.var() == pytest.approx((1 - k_inf) * p_prior, rel=0.1)


def test_numpy_scalar_filter_equals_filterpy() -> None:
    from dat_runtime.core.kalman import NumpyScalarKalman

    rng = np.random.default_rng(4)
    a, b = ScalarKalman(0.3, 2.0, 1.5, 0.02, 0.7), NumpyScalarKalman(0.3, 2.0, 1.5, 0.02, 0.7)
    for k in range(2000):
        v = float(rng.normal()) * 0.1
        z = None if k % 7 == 3 else float(rng.normal()) * 2  # missing measurements keep the prior
        assert a.step(v, z) == pytest.approx(b.step(v, z), rel=1e-12, abs=1e-12)
        assert a.p == pytest.approx(b.p, rel=1e-12, abs=1e-15)
