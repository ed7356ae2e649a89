"""The unscented transform: exact moments, linear propagation, quaternion sign invariance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from almpc.geometry import quaternion as qt
from almpc.models.mlp import DiscreteTimeMLP
from almpc.systems.state import Q, make_state, state_boxminus
from almpc.uncertainty.unscented import UnscentedTransform, euclidean

from .ut_cases import mean_tolerance, random_state, tangent_linear_map


def random_spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def test_paper_weights_and_lambda():
    ut = UnscentedTransform()
    n, lam = 12, 1e-6 * 13 - 12
    assert ut.lam == pytest.approx(lam, rel=1e-14)
    assert ut.weights_mean[0] == pytest.approx(lam / (n + lam), rel=1e-12)
    assert ut.weights_mean[1:] == pytest.approx(np.full(24, 1 / (2 * (n + lam))), rel=1e-12)
    assert ut.weights_cov[0] == pytest.approx(lam / (n + lam) + 1 - 1e-6 + 2, rel=1e-12)
    assert ut.weights_mean.sum() == pytest.approx(1.0, abs=1e-9)
    assert ut.num_points == 25


@pytest.mark.parametrize("alpha", [1e-3, 0.5, 1.0])
def test_sigma_points_reproduce_mean_and_covariance_on_state_manifold(alpha):
    rng = np.random.default_rng(0)
    ut = UnscentedTransform(alpha=alpha)
    for _ in range(5):
        mean = random_state(rng)
        cov = random_spd(rng, 12, scale=0.01)
        m, c = ut.mean_and_covariance(ut.sigma_points(mean, cov))
        np.testing.assert_allclose(state_boxminus(m, mean), 0.0, atol=mean_tolerance(ut))
        np.testing.assert_allclose(c, cov, atol=1e-12)


def test_euclidean_linear_model_gives_exact_propagated_covariance():
    rng = np.random.default_rng(1)
    n = 6
    ut = UnscentedTransform(manifold=euclidean(n))
    A, b = rng.standard_normal((n, n)), rng.standard_normal(n)
    mean, cov = rng.standard_normal(n), random_spd(rng, n)
    m, c = ut.propagate(lambda X: X @ A.T + b, mean, cov)
    np.testing.assert_allclose(m, A @ mean + b, atol=1e-10)
    np.testing.assert_allclose(c, A @ cov @ A.T, atol=1e-9)


def test_state_manifold_linear_map_gives_exact_covariance():
    """x' = [p + dt v, A v, q ⊗ r, B w] is linear in the tangent space: Sigma' = J Sigma J^T."""
    rng = np.random.default_rng(2)
    fn, J = tangent_linear_map(rng)
    ut = UnscentedTransform()
    for _ in range(3):
        mean, cov = random_state(rng), random_spd(rng, 12, scale=0.05)
        m, c = ut.propagate(fn, mean, cov)
        np.testing.assert_allclose(state_boxminus(m, fn(mean[None])[0]), 0.0, atol=1e-9)
        np.testing.assert_allclose(c, J @ cov @ J.T, atol=1e-9)


def test_quaternion_mean_is_invariant_under_sign_flips():
    rng = np.random.default_rng(3)
    ut = UnscentedTransform(alpha=0.5)  # large spread: sign errors would show
    mean, cov = random_state(rng), random_spd(rng, 12, scale=0.05)
    flipped_mean = mean.copy()
    flipped_mean[Q] *= -1
    m1, c1 = ut.mean_and_covariance(ut.sigma_points(mean, cov))
    m2, c2 = ut.mean_and_covariance(ut.sigma_points(flipped_mean, cov))
    np.testing.assert_allclose(qt.angle_between(m1[Q], m2[Q]), 0.0, atol=1e-12)
    np.testing.assert_allclose(c1, c2, atol=1e-12)
    # flip the sign of every other propagated point: the same attitudes, the same moments
    points = ut.sigma_points(mean, cov)
    points[::2, Q] *= -1
    m3, c3 = ut.mean_and_covariance(points)
    np.testing.assert_allclose(qt.angle_between(m3[Q], m1[Q]), 0.0, atol=1e-12)
    np.testing.assert_allclose(c3, c1, atol=1e-12)


def test_network_propagation_matches_linearisation_for_small_alpha():
    """With alpha = 1e-3 the points sit within 4e-3 sigma: Sigma' = J Sigma J^T to high accuracy."""
    rng = np.random.default_rng(4)
    sizes = (14, 16, 8, 10)
    weights = [0.5 * rng.standard_normal((o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    biases = [0.1 * rng.standard_normal(o) for o in sizes[1:]]
    model = DiscreteTimeMLP(weights, biases, np.zeros(14), np.ones(14), np.zeros(10), np.full(10, 0.05),
                            dt=0.01)
    x0 = make_state([0, 0, 1], [0.3, -0.2, 0.1], qt.normalize([1, 0.1, -0.1, 0.05]), [0.2, 0.1, -0.3])
    u = np.full(4, 0.6)
    cov = random_spd(rng, 12, scale=1e-6)
    ut = UnscentedTransform()
    _, c = ut.propagate(lambda X: model.step(X, np.broadcast_to(u, (X.shape[0], 4))), x0, cov)
    # finite-difference Jacobian of the tangent map d -> h(x0 ⊞ d) ⊟ h(x0)
    from almpc.systems.state import state_boxplus
    y0 = model.step(x0, u)
    eps = 1e-6
    J = np.stack([(state_boxminus(model.step(state_boxplus(x0, eps * e), u), y0)
                   - state_boxminus(model.step(state_boxplus(x0, -eps * e), u), y0)) / (2 * eps)
                  for e in np.eye(12)], axis=1)
    # the UT keeps O(Sigma^2) curvature terms a linearisation drops: relative 1e-6 at this Sigma
    np.testing.assert_allclose(c, J @ cov @ J.T, rtol=1e-5, atol=1e-14)


def test_rejects_bad_input():
    ut = UnscentedTransform()
    with pytest.raises(ValueError, match="cov"):
        ut.sigma_points(make_state(), -np.eye(12))
    with pytest.raises(ValueError, match="mean"):
        ut.sigma_points(np.zeros(12), np.eye(12))
    with pytest.raises(ValueError, match="alpha"):
        UnscentedTransform(alpha=0.0)


def test_fast_one_to_many_state_operations_equal_the_reference_ones():
    from almpc.systems.state import state_boxplus
    from almpc.uncertainty.unscented import fast_state_boxminus, fast_state_boxplus

    rng = np.random.default_rng(5)
    x = random_state(rng)
    # rotation vectors from 1e-12 rad to just below pi, in every direction
    angles = np.concatenate([[0.0, 1e-12, 1e-7, 1e-3], rng.uniform(0, np.pi - 1e-3, 40), [np.pi - 1e-6]])
    axes = qt.normalize(rng.standard_normal((angles.size, 3)))
    dx = np.concatenate([rng.standard_normal((angles.size, 6)), axes * angles[:, None],
                         rng.standard_normal((angles.size, 3))], axis=1)
    np.testing.assert_allclose(fast_state_boxplus(x, dx), state_boxplus(x, dx), atol=1e-15)
    np.testing.assert_allclose(fast_state_boxplus(x, dx[7]), state_boxplus(x, dx[7]), atol=1e-15)
    X = state_boxplus(x, dx)
    X[::3, Q] *= -1  # the other sign of the same attitudes
    np.testing.assert_allclose(fast_state_boxminus(X, x), state_boxminus(X, x), atol=1e-13)
    np.testing.assert_allclose(fast_state_boxminus(X, x), dx, atol=1e-9)  # round trip (near pi: 1e-9)


@pytest.mark.parametrize("alpha, rtol, mean_atol", [(0.5, 1e-11, 1e-12), (1e-3, 1e-7, 2e-10)])
def test_compiled_ut_of_the_network_equals_the_numpy_reference(alpha, rtol, mean_atol):
    """FastModelUT == UnscentedTransform.propagate(model.step); at alpha = 1e-3 the weights of ~1e6
    amplify round-off (see module doc), hence the looser tolerance there."""
    from almpc.models.factory import random_discrete_mlp
    from almpc.uncertainty.compiled import FastModelUT

    rng = np.random.default_rng(21)
    ut = UnscentedTransform(alpha=alpha)
    for residual, position_update, frame in ((True, "euler", "world"), (False, "euler", "world"),
                                             (True, "trapezoid", "world"), (False, "trapezoid", "world"),
                                             (True, "trapezoid", "heading"), (False, "euler", "heading")):
        model = random_discrete_mlp(rng, hidden_sizes=(16, 8, 8), dt=0.05, residual=residual, last_scale=0.1)
        model = dataclasses.replace(model, position_update=position_update, frame=frame)
        fast = FastModelUT(model, ut)
        W, b = model.last_layer
        W = W + 0.01 * rng.standard_normal(W.shape)
        for _ in range(3):
            x = random_state(rng)
            x[Q] *= rng.choice([-1.0, 1.0])  # either hemisphere
            u = 0.6 + 0.05 * rng.standard_normal(4)
            cov = random_spd(rng, 12, 1e-4)
            mean, Sigma = fast.propagate(x, u, W, b, ut.sigma_deltas(cov))
            points = ut.sigma_points(x, cov)
            U = np.broadcast_to(u, (25, 4))
            mean_ref, Sigma_ref = ut.mean_and_covariance(model.step(points, U, W, b))
            np.testing.assert_allclose(state_boxminus(mean, mean_ref), 0.0, atol=mean_atol)
            np.testing.assert_allclose(Sigma, Sigma_ref, rtol=rtol, atol=rtol * np.abs(Sigma_ref).max())
            phi, x_next = fast.features_and_step(x, u, W, b)
            np.testing.assert_allclose(phi, model.features(x, u), rtol=1e-13, atol=1e-14)
            np.testing.assert_allclose(x_next, model.step(x, u, W, b), rtol=1e-13, atol=1e-14)
            # another last layer on the same features (the learner guard's reference prediction)
            W2, b2 = W + 0.05 * rng.standard_normal(W.shape), b - 0.02
            np.testing.assert_allclose(fast.step_from_features(x, phi, W2, b2), model.step(x, u, W2, b2),
                                       rtol=1e-13, atol=1e-14)
