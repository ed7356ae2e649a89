"""Property-based (Hypothesis) tests of the unscented transform's moments, over drawn alphas,
covariance scales and conditioning, means and linear maps; the seeded tests in test_unscented.py
check the same properties at a few fixed points.

Tolerances: the sigma points reproduce the covariance to 1e-12 (absolute; covariances here are at
most ~0.5) and the mean to 1e-12 for alpha >= 0.1; for smaller alpha the mean sums 24 deviations
with weights 1 / (2 (n + lambda)) (up to 4e4 at alpha = 1e-3), which amplifies their float64
round-off (~1e-16 of |x|) by that factor, so the bound is scaled accordingly.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from almpc.systems.state import state_boxminus
from almpc.uncertainty.unscented import UnscentedTransform, euclidean

from .ut_cases import mean_tolerance, random_state, tangent_linear_map

alphas = st.one_of(st.sampled_from([1e-3, 1.0]), st.floats(1e-3, 1.0))
seeds = st.integers(0, 2**32 - 1)
log_scales = st.floats(-6.0, -1.0)      # covariance scale 1e-6 .. 0.1
log_conditions = st.floats(0.0, 6.0)    # eigenvalue spread 1 .. 1e6


def drawn_covariance(rng, n, scale, condition):
    """SPD ``(n, n)``: random orientation, eigenvalues log-spaced over ``condition``, largest ``scale``."""
    Qm, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = scale * np.logspace(-np.log10(condition), 0, n)
    return (Qm * eig) @ Qm.T


@settings(max_examples=150, deadline=None)
@given(seed=seeds, alpha=alphas, log_scale=log_scales, log_cond=log_conditions)
def test_sigma_points_reproduce_mean_and_covariance_on_the_state_manifold(seed, alpha, log_scale, log_cond):
    rng = np.random.default_rng(seed)
    ut = UnscentedTransform(alpha=alpha)
    mean = random_state(rng)
    cov = drawn_covariance(rng, 12, 10**log_scale, 10**log_cond)
    m, c = ut.mean_and_covariance(ut.sigma_points(mean, cov))
    np.testing.assert_allclose(state_boxminus(m, mean), 0.0, atol=mean_tolerance(ut, np.abs(mean).max()))
    np.testing.assert_allclose(c, cov, atol=1e-12, rtol=0)


@settings(max_examples=150, deadline=None)
@given(seed=seeds, alpha=alphas, n=st.integers(1, 8), log_scale=st.floats(-6.0, 1.0), log_cond=log_conditions)
def test_sigma_points_reproduce_mean_and_covariance_in_euclidean_space(seed, alpha, n, log_scale, log_cond):
    rng = np.random.default_rng(seed)
    ut = UnscentedTransform(alpha=alpha, manifold=euclidean(n))
    mean = rng.standard_normal(n)
    cov = drawn_covariance(rng, n, 10**log_scale, 10**log_cond)
    m, c = ut.mean_and_covariance(ut.sigma_points(mean, cov))
    np.testing.assert_allclose(m, mean, atol=mean_tolerance(ut, np.abs(mean).max()), rtol=0)
    np.testing.assert_allclose(c, cov, atol=1e-12 * max(1.0, 10**log_scale), rtol=0)


@settings(max_examples=150, deadline=None)
@given(seed=seeds, alpha=alphas, n=st.integers(1, 8), m_out=st.integers(1, 8), log_scale=log_scales)
def test_the_transform_is_exact_for_linear_maps(seed, alpha, n, m_out, log_scale):
    """y = A x + b, A (m, n): mean A mu + b and covariance A Sigma A^T, for any alpha (Euclidean)."""
    rng = np.random.default_rng(seed)
    A, b = rng.standard_normal((m_out, n)), rng.standard_normal(m_out)
    ut_in = UnscentedTransform(alpha=alpha, manifold=euclidean(n))
    mean, cov = rng.standard_normal(n), drawn_covariance(rng, n, 10**log_scale, 10.0)
    Y = ut_in.sigma_points(mean, cov) @ A.T + b
    # the output has 2n + 1 points of dimension m: the UT's mean and covariance formulas, by hand
    wm, wc = ut_in.weights_mean, ut_in.weights_cov
    mu = Y[0] + wm @ (Y - Y[0])
    dev = Y - mu
    S = (dev * wc[:, None]).T @ dev
    scale = np.abs(A).sum(axis=1).max()
    np.testing.assert_allclose(mu, A @ mean + b, rtol=0,
                               atol=mean_tolerance(ut_in, scale * max(1.0, np.abs(mean).max())) * 10)
    np.testing.assert_allclose(S, A @ cov @ A.T, rtol=0, atol=1e-12 * scale**2 * max(1.0, 10**log_scale))
    if m_out == n:  # the same through propagate (input and output on one manifold)
        m2, c2 = ut_in.propagate(lambda X: X @ A.T + b, mean, cov)
        np.testing.assert_allclose(m2, mu, atol=1e-12 * max(1.0, np.abs(mu).max()))
        np.testing.assert_allclose(c2, 0.5 * (S + S.T), atol=1e-15 * scale**2)


@settings(max_examples=100, deadline=None)
@given(seed=seeds, alpha=alphas, log_scale=st.floats(-6.0, -2.0))
def test_the_transform_is_exact_for_maps_linear_in_the_tangent_space(seed, alpha, log_scale):
    """x' = [p + dt v, A v, q ⊗ r, B w]: Sigma' = J Sigma J^T on the state manifold."""
    rng = np.random.default_rng(seed)
    fn, J = tangent_linear_map(rng)
    ut = UnscentedTransform(alpha=alpha)
    mean, cov = random_state(rng), drawn_covariance(rng, 12, 10**log_scale, 100.0)
    m, c = ut.propagate(fn, mean, cov)
    gain = max(1.0, np.abs(J).sum(axis=1).max())
    np.testing.assert_allclose(state_boxminus(m, fn(mean[None])[0]), 0.0,
                               atol=mean_tolerance(ut, np.abs(mean).max()) * gain * 10)
    np.testing.assert_allclose(c, J @ cov @ J.T, atol=1e-12 * gain**2, rtol=0)
