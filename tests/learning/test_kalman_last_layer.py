"""The Kalman last layer: the batch Bayesian posterior without mean reversion, the compiled twin,
the stationary prior (bounded weights and covariance), the innovation clip, rollback of theta and P."""

from __future__ import annotations

import math

import numpy as np
import pytest

from almpc.learning.online import KalmanLastLayer, output_noise_std, reference_features
from almpc.uncertainty.compiled import FastModelUT
from almpc.uncertainty.unscented import UnscentedTransform

from .test_learner_guard_rails import clean_stream
from .test_online_learners import random_model, random_transition

NOISE = np.full(10, 2e-3)  # physical output units; random_model's output_std is 0.02: r = lag * 0.01


def kalman(model, compiled=False, **kw):
    if compiled:
        fast = FastModelUT(model, UnscentedTransform())
        kw.update(compiled=True, forward=fast.features_and_step, output=fast.step_from_features)
    return KalmanLastLayer(model, noise_std=NOISE, **kw)


def batch_posterior(model, learner, Phi, Y, rho=None):
    """Bayesian linear regression per output: prior N(theta0_j, P0_j), rows Phi~ (N, n), noise of
    row i ``rho_i r_j`` (``rho (N,)``, default 1: weighted least squares with the prior)."""
    rho = np.ones(len(Phi)) if rho is None else np.asarray(rho)
    W0, b0 = model.last_layer
    theta0 = np.concatenate([W0, b0[:, None]], axis=1)
    P0 = learner.prior_covariance
    means, covs = [], []
    for j in range(theta0.shape[0]):
        prec0 = np.linalg.inv(P0[j])
        wPhi = Phi / (rho[:, None] * learner.noise_variance[j])
        prec = prec0 + Phi.T @ wPhi
        cov = np.linalg.inv(prec)
        means.append(cov @ (prec0 @ theta0[j] + wPhi.T @ Y[:, j]))
        covs.append(cov)
    return np.array(means), np.array(covs)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("lag", [1, 5])
@pytest.mark.parametrize("power", [0.0, 2.0])
def test_without_mean_reversion_the_filter_is_the_batch_bayesian_posterior(compiled, lag, power):
    """``power`` 2 (the default): each row's noise is scaled by ``max(1, |phi|^2 / |phi_ref|^2)^2``
    (the posterior of that weighted regression); the rows' scales differ (up to ~1000x)."""
    model, stream = clean_stream(11, 60, scale=0.1)
    learner = kalman(model, compiled, lag=lag, memory=math.inf, innovation_clip=None, guard=None,
                     extrapolation_power=power)
    ref_sq = float(reference_features(model) @ reference_features(model))
    Phi, Y, rho = [], [], []
    for x, u, x_next in stream:
        learner.observe(x, u, x_next)
        phi = model.features(x, u)
        Phi.append(np.append(phi, 1.0))
        rho.append(max(1.0, float(phi @ phi) / ref_sq) ** power)
        assert learner.noise_scale(phi) == pytest.approx(rho[-1], rel=1e-12)
        Y.append(learner.last_target)  # the targets the filter was given (quaternion ray: see online.py)
    rho = np.array(rho)
    if power > 0:
        assert np.ptp(rho) > 1.0 and learner.extrapolated_updates == np.sum(rho > 1)  # unequal rows
    # the flight counter (LEARNER_COUNTERS) is the same count, raw filter (guard=None) included
    assert learner.counters["extrapolated_updates"] == np.sum(rho > 1)
    mean, cov = batch_posterior(model, learner, np.array(Phi), np.array(Y), rho)
    W, b = learner.last_layer
    theta = np.concatenate([W, b[:, None]], axis=1)
    np.testing.assert_allclose(theta, mean, rtol=0, atol=1e-9 * np.abs(mean).max())
    np.testing.assert_allclose(learner.covariance, cov, rtol=0, atol=1e-9 * np.abs(cov).max())
    np.testing.assert_allclose(learner.noise_variance, lag * (NOISE / model.output_std) ** 2, rtol=1e-15)


def test_the_compiled_filter_equals_the_numpy_one():
    model, stream = clean_stream(12, 80, scale=0.2)
    ref, fast = kalman(model, memory=0.5), kalman(model, True, memory=0.5)
    for x, u, x_next in stream:
        e_ref, e_fast = ref.observe(x, u, x_next), fast.observe(x, u, x_next)
        assert e_fast == pytest.approx(e_ref, rel=1e-10, abs=1e-14)
    for a, b in zip(ref.last_layer, fast.last_layer, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-10, atol=1e-14)
    assert fast.innovations_clipped == ref.innovations_clipped


def test_the_prior_is_stationary_weights_stay_bounded_and_p_stays_symmetric_psd_below_p0():
    """Pure-noise targets for many memories: P stays symmetric PSD and below P0 (Loewner), the mean
    within a few prior stds of the offline layer; without data the state relaxes to the prior as
    ``a^n`` exactly."""
    rng = np.random.default_rng(13)
    model = random_model(rng)
    learner = kalman(model, memory=0.2, guard=None)  # dt 0.01 s: a = exp(-0.05) per update
    P0 = learner.prior_covariance
    inv_sqrt = np.stack([np.diag(1.0 / np.sqrt(np.diag(p))) for p in P0])
    W0, b0 = model.last_layer
    theta0 = np.concatenate([W0, b0[:, None]], axis=1)
    for k in range(600):
        x, u = random_transition(rng)
        x_next = model.step(x, u) + np.r_[np.zeros(3), rng.standard_normal(10) * 0.05]
        x_next[6:10] /= np.linalg.norm(x_next[6:10])
        learner.observe(x, u, x_next)
        if k % 50 == 0:
            P = learner.covariance
            np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), rtol=0, atol=1e-15)
            for j in range(10):
                assert np.linalg.eigvalsh(P[j]).min() > -1e-15
                assert np.linalg.eigvalsh(inv_sqrt[j] @ P[j] @ inv_sqrt[j]).max() <= 1 + 1e-9
            W, b = learner.last_layer
            prior_sd = np.sqrt(np.diagonal(P0, axis1=1, axis2=2))
            dev = (np.concatenate([W, b[:, None]], axis=1) - theta0) / prior_sd
            assert np.abs(dev).max() < 8.0  # bounded: a handful of prior stds, not a random walk's growth
    # no data: theta - theta0 and P - P0 decay by a and a^2 per (prediction-only) update
    from almpc.learning.online import _kalman_predict_compiled

    theta, P = learner._theta.copy(), learner.covariance
    t1, P1 = theta.copy(), P.copy()
    _kalman_predict_compiled(t1, P1, learner._theta0, learner._P0, learner.decay)
    a = learner.decay
    np.testing.assert_allclose(t1 - theta0, a[:, None] * (theta - theta0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(P1 - P0, (a**2)[:, None, None] * (P - P0), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("compiled", [False, True])
def test_the_innovation_clip_bounds_one_outlier_step(compiled):
    """A 1000-sigma outlier moves the prediction at its own features by exactly clip * sqrt(S) *
    phi~^T P phi~ / S, per output (the trust region), and the clip is counted."""
    rng = np.random.default_rng(14)
    model = random_model(rng)
    learner = kalman(model, compiled, memory=math.inf, innovation_clip=3.0, guard=None,
                     extrapolation_power=0.0)
    x, u = random_transition(rng)
    phi_t = np.append(model.features(x, u), 1.0)
    P = learner.covariance
    s_pp = np.einsum("h,jhg,g->j", phi_t, P, phi_t)
    S = s_pp + learner.noise_variance
    x_next = model.step(x, u)
    x_next[3:6] += 10.0  # velocity outputs far off: 1e4 normalised units
    W0, b0 = model.last_layer
    y0 = W0 @ phi_t[:-1] + b0
    learner.observe(x, u, x_next)
    W, b = learner.last_layer
    moved = W @ phi_t[:-1] + b - y0
    np.testing.assert_allclose(np.abs(moved[:3]), 3.0 * np.sqrt(S[:3]) * s_pp[:3] / S[:3], rtol=1e-9)
    assert learner.innovations_clipped == 3


def test_epistemic_covariance_is_the_prior_at_reset_and_shrinks_where_data_were_seen():
    model, stream = clean_stream(15, 30, scale=0.1)
    learner = kalman(model)
    x, u, _ = stream[0]
    phi = model.features(x, u)
    phi_t = np.append(phi, 1.0)
    prior = np.diag(learner.epistemic_covariance(phi))
    P0 = learner.prior_covariance
    np.testing.assert_allclose(prior, np.einsum("h,jhg,g->j", phi_t, P0, phi_t) * model.output_std**2,
                               rtol=1e-12)
    C = learner.epistemic_covariance(phi)
    np.testing.assert_array_equal(C, np.diag(np.diag(C)))
    for x1, u1, x2 in stream:
        learner.observe(x1, u1, x2)
    after = np.diag(learner.epistemic_covariance(phi))
    assert np.all(after < 0.5 * prior) and np.all(after > 0)


def test_the_prior_puts_its_variance_on_the_bias_and_the_weight_fraction_on_w():
    rng = np.random.default_rng(16)
    model = random_model(rng)
    learner = kalman(model, prior_std=0.7, weight_fraction=0.25)
    phi_ref = reference_features(model)
    P0 = learner.prior_covariance[0]
    assert P0[-1, -1] == pytest.approx(0.49, rel=1e-14)
    # at the reference features the weights' part of the prior output variance is the fraction
    assert phi_ref @ P0[:-1, :-1] @ phi_ref == pytest.approx(0.25 * 0.49, rel=1e-12)


def test_a_non_finite_layer_rolls_back_theta_and_p_together():
    model, stream = clean_stream(17, 40, scale=0.1)
    learner = kalman(model, compiled=True)
    for x, u, x_next in stream[:20]:
        learner.observe(x, u, x_next)
    good_theta, good_P = (a.copy() for a in learner._guard.good)
    W, b = learner.last_layer
    learner.set_last_layer(np.full_like(W, 1e300), b)  # the prediction overflows: diverged
    x, u, x_next = stream[20]
    with np.errstate(over="ignore", invalid="ignore"):
        learner.observe(x, u, x_next)
    assert learner.counters["rolled_back"] == 1
    np.testing.assert_array_equal(learner._theta, good_theta)
    np.testing.assert_array_equal(learner.covariance, good_P)


@pytest.mark.parametrize("kw, field", [({"lag": 0}, "lag"), ({"memory": 0.0}, "memory"),
                                       ({"prior_std": float("nan")}, "prior_std"),
                                       ({"innovation_clip": -1.0}, "innovation_clip"),
                                       ({"weight_fraction": 1.5}, "weight_fraction"),
                                       ({"extrapolation_power": -1.0}, "extrapolation_power"),
                                       ({"noise_std": np.zeros(10)}, "noise_std")])
def test_bad_arguments_name_the_field(kw, field):
    model = random_model(np.random.default_rng(18))
    args = {"noise_std": NOISE, **kw}
    with pytest.raises(ValueError, match=field):
        KalmanLastLayer(model, **args)


def test_output_noise_std_per_block():
    s = output_noise_std(0.02, 0.01, 0.1)
    np.testing.assert_allclose(s, [0.02] * 3 + [0.01 / (2 * math.sqrt(3))] * 4 + [0.1] * 3, rtol=1e-15)
    with pytest.raises(ValueError, match="w_rmse"):
        output_noise_std(0.02, 0.01, 0.0)


def test_the_innovation_based_noise_estimate_rises_on_noisy_data_and_its_twins_agree():
    rng = np.random.default_rng(19)
    model = random_model(rng)
    ref, fast = kalman(model, noise_window=0.2), kalman(model, True, noise_window=0.2)
    for _ in range(200):
        x, u = random_transition(rng)
        x_next = model.step(x, u) + np.r_[np.zeros(3), 0.02 * rng.standard_normal(3), np.zeros(7)]
        ref.observe(x, u, x_next)
        fast.observe(x, u, x_next)
    np.testing.assert_allclose(fast.noise_variance, ref.noise_variance, rtol=1e-9)
    # velocity outputs: noise 0.02 on output std 0.02, i.e. r ~ 1 normalised, far above the floor 0.01
    assert np.all(ref.noise_variance[:3] > 0.3) and np.all(ref.noise_variance[:3] < 3.0)
    np.testing.assert_allclose(ref.noise_variance[7:], ref.noise_floor[7:])  # the noiseless outputs


def test_the_tracking_time_rule_gives_the_bias_that_steady_state_gain():
    """Bias only (weight_fraction 0): a scalar filter per output; after many updates its gain
    ``P_post / r`` is ``K = dt_update / tracking_time`` (the rule's process noise)."""
    rng = np.random.default_rng(20)
    model = random_model(rng)  # dt 0.01 s
    learner = kalman(model, lag=1, tracking_time=0.5, weight_fraction=0.0, guard=None,
                     extrapolation_power=0.0)  # the rule on the unscaled noise
    x, u = random_transition(rng)
    for _ in range(1500):
        learner.observe(x, u, model.step(x, u))
    gain = learner.covariance[:, -1, -1] / learner.noise_variance
    np.testing.assert_allclose(gain, 0.01 / 0.5, rtol=0.02)


@pytest.mark.parametrize("lock", ["collective", "all"])
def test_the_gain_lock_keeps_the_input_gain_at_the_transition_and_p_psd(lock):
    from almpc.learning.online import feature_input_jacobian

    model, stream = clean_stream(21, 40, scale=0.3)
    # (no process noise: the lock keeps the gain of the state before the measurement update, i.e.
    # after the random walk's mean reversion, which moves the gain itself by ~1e-9 per update)
    locked = kalman(model, gain_lock=lock, guard=None, memory=math.inf)
    free = kalman(model, guard=None, memory=math.inf)
    D = np.full((4, 1), 0.5) if lock == "collective" else np.eye(4)
    for x, u, x_next in stream:
        J = feature_input_jacobian(model, x, u) @ D          # (H, k)
        gain_before = [L.last_layer[0] @ J for L in (locked, free)]
        locked.observe(x, u, x_next)
        free.observe(x, u, x_next)
        np.testing.assert_allclose(locked.last_layer[0] @ J, gain_before[0], rtol=0, atol=1e-9)
    assert np.abs(free.last_layer[0] @ J - gain_before[1]).max() > 1e-4  # the free filter moves it
    for P in locked.covariance:
        np.testing.assert_allclose(P, P.T, atol=1e-15)
        assert np.linalg.eigvalsh(P).min() > -1e-10  # singular along the locked directions (round-off)


def test_the_noise_scale_is_one_up_to_the_reference_features_and_grows_as_the_norm_squared():
    model = random_model(np.random.default_rng(22))
    phi_ref = reference_features(model)
    for power, expected in ((0.0, 1.0), (1.0, 4.0), (2.0, 16.0)):
        learner = kalman(model, extrapolation_power=power)
        assert learner.noise_scale(phi_ref) == pytest.approx(1.0, rel=1e-12)
        assert learner.noise_scale(0.5 * phi_ref) == 1.0  # inside the reference norm: the rule's noise
        assert learner.noise_scale(2.0 * phi_ref) == pytest.approx(expected, rel=1e-12)


def test_the_extrapolation_count_is_a_learner_counter_zeroed_by_reset():
    """``counters["extrapolated_updates"]``: the transitions with ``noise_scale(phi) > 1`` (recomputed
    here from the features), with the guard rails' counters; reset zeroes it."""
    model, stream = clean_stream(13, 40, scale=0.1)
    learner = kalman(model)
    expected = sum(learner.noise_scale(model.features(x, u)) > 1.0 for x, u, _ in stream)
    for x, u, x_next in stream:
        learner.observe(x, u, x_next)
    assert expected > 0
    assert learner.counters["extrapolated_updates"] == expected
    assert type(learner.counters["extrapolated_updates"]) is int
    learner.reset()
    assert learner.counters["extrapolated_updates"] == 0


@pytest.mark.parametrize("compiled", [False, True])
def test_the_gain_trust_region_holds_every_input_gain_within_its_bound_of_the_offline_model(compiled):
    """After every update the input gains ``c . W_j`` along an orthonormal basis of ``dphi/du`` at the
    transition (Gram-Schmidt by numpy's QR: an independent implementation, signs aside) are within
    ``gain_trust`` prior stds of the offline layer's (1e-9 relative); the free filter leaves that
    range on the same stream; P stays symmetric PSD."""
    from almpc.learning.online import feature_input_jacobian

    model, stream = clean_stream(23, 60, scale=0.3)
    trust = 0.3  # prior stds: small, so that this stream pushes the gains past it
    # with the default mean reversion (without process noise, conditionings at earlier transitions
    # leave no variance in W to condition on once their bases span it: H = 8 here)
    bounded = kalman(model, compiled, gain_trust=trust, guard=None, memory=0.5)
    free = kalman(model, compiled, guard=None, memory=0.5)
    W0 = model.last_layer[0]
    bound = trust * np.sqrt(bounded.prior_covariance[:, 0, 0])[:, None]         # (10, 1)
    worst_free = 0.0
    for x, u, x_next in stream:
        bounded.observe(x, u, x_next)
        free.observe(x, u, x_next)
        basis, _ = np.linalg.qr(feature_input_jacobian(model, x, u))            # (H, 4)
        drift = (bounded.last_layer[0] - W0) @ basis                             # (10, 4)
        assert np.all(np.abs(drift) <= bound * (1 + 1e-9))
        worst_free = max(worst_free, float(np.max(np.abs((free.last_layer[0] - W0) @ basis) / bound)))
    assert worst_free > 1.5 and bounded.gain_trust_updates > 0  # the bound acts on this stream
    for P in bounded.covariance:
        np.testing.assert_allclose(P, P.T, atol=1e-15)
        assert np.linalg.eigvalsh(P).min() > -1e-10


def test_inside_its_bound_the_gain_trust_region_changes_nothing():
    model, stream = clean_stream(24, 40, scale=0.3)
    wide, free = kalman(model, gain_trust=1e6), kalman(model)
    for x, u, x_next in stream:
        assert wide.observe(x, u, x_next) == free.observe(x, u, x_next)
    assert wide.gain_trust_updates == 0
    np.testing.assert_array_equal(wide.covariance, free.covariance)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan])
def test_a_bad_gain_trust_is_refused_naming_the_field(value):
    with pytest.raises(ValueError, match="gain_trust"):
        kalman(random_model(np.random.default_rng(25)), gain_trust=value)
