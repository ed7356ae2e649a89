"""The Kalman last layer's innovation-adaptive covariance (``adapt_window``): the monitor's F test is
calibrated (its false-alarm rate on chi-square NIS), the NIS is the direct computation, the inflation
is covariance matching bounded by the prior, and on a linear-Gaussian stream with a step the filter
re-converges within a stated number of samples while P stays below the prior; on the same stream
without the step it does not inflate beyond the stated rate."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import f as f_dist

from almpc.learning.online import (
    InnovationMonitor,
    KalmanLastLayer,
    bias_inflation,
    inflation_toward_prior,
    normalised_target,
)
from almpc.uncertainty.compiled import FastModelUT
from almpc.uncertainty.unscented import UnscentedTransform

from .test_online_learners import random_model, random_transition

NOISE = np.full(10, 2e-3)  # physical; random_model's output_std 0.02: r = lag * 0.01 (normalised)


def kalman(model, compiled=False, **kw):
    if compiled:
        fast = FastModelUT(model, UnscentedTransform())
        kw.update(compiled=True, forward=fast.features_and_step, output=fast.step_from_features)
    return KalmanLastLayer(model, noise_std=NOISE, **kw)


def noisy_next(model, rng, x, u, offset=0.0):
    """A linear-Gaussian transition: the offline model's step, plus ``offset`` [m/s] on v_x, plus
    noise of the filter's own std on v, q and w (q renormalised)."""
    x_next = model.step(x, u)
    x_next[3] += offset
    x_next[3:] += NOISE[0] * rng.standard_normal(10)
    x_next[6:10] /= np.linalg.norm(x_next[6:10])
    return x_next


@pytest.mark.parametrize("lag", [1, 5])
def test_the_monitor_rejects_consistent_nis_at_its_stated_rate(lag):
    """chi^2(1) NIS, ``lag`` consecutive values equal (fully overlapping transitions): alarms per test
    within the binomial 4-sigma band of ``false_alarm`` (lag 1: the test is exact; lag 5: the block
    holds window / lag independent values, as the monitor assumes)."""
    rng = np.random.default_rng(31)
    alpha, window, n_out = 0.02, 20, 10
    mon = InnovationMonitor(n_out, window, lag, alpha, baseline=20 * window)
    for _ in range(1500 * window // lag):
        z2 = rng.standard_normal(n_out) ** 2
        for _ in range(lag):
            mon.add(z2)
    assert mon.tests == n_out * 1499  # the first block only starts the baseline
    rate, sd = mon.alarms / mon.tests, np.sqrt(alpha * (1 - alpha) / mon.tests)
    assert abs(rate - alpha) < 4 * sd, (rate, alpha)
    assert mon.threshold(20) == pytest.approx(f_dist.ppf(1 - alpha, window / lag, 20 * window / lag))


def test_the_monitor_fires_on_a_rise_and_its_baseline_follows_a_lasting_one():
    rng = np.random.default_rng(32)
    mon = InnovationMonitor(2, 10, 1, 1e-4, baseline=100)
    for _ in range(300):
        mon.add(0.05 * rng.standard_normal(2) ** 2)  # a stationary level 0.05, not 1: relative test
    assert mon.alarms == 0 and mon.level == pytest.approx([0.05, 0.05], rel=0.5)
    verdicts = []
    for _ in range(300):  # output 0's innovations rise 30-fold and stay there
        v = mon.add(np.array([1.5, 0.05]) * rng.standard_normal(2) ** 2)
        if v is not None:
            verdicts.append(v[0])
    first = np.array(verdicts[:2])
    assert first[:, 0].all() and not first[:, 1].any()
    assert not np.array(verdicts[-10:])[:, 0].any()  # the rise became the level (baseline 100 updates)


def test_the_nis_is_the_direct_computation():
    """``last_nis`` = (target - theta^- phi~)^2 / (phi~^T P^- phi~ + r rho) with the predicted
    (mean-reverted) ``theta^-, P^-``, for both twins."""
    rng = np.random.default_rng(33)
    model = random_model(rng)
    for compiled in (False, True):
        learner = kalman(model, compiled, lag=5, adapt_window=0.1, guard=None)
        for _ in range(30):
            x, u = random_transition(rng)
            x_next = noisy_next(model, rng, x, u, offset=0.01)
            a = learner.decay[:, None]
            theta = learner._theta0 + a * (learner._theta - learner._theta0)
            P = (a * a)[:, :, None] * learner.covariance + (1 - a * a)[:, :, None] * learner.prior_covariance
            phi_t = np.append(model.features(x, u), 1.0)
            target = normalised_target(model, x, x_next, theta @ phi_t)
            r = learner.noise_variance * learner.noise_scale(phi_t[:-1])
            S = np.einsum("h,jhg,g->j", phi_t, P, phi_t) + r
            learner.observe(x, u, x_next)
            np.testing.assert_allclose(learner.last_nis, (target - theta @ phi_t) ** 2 / S, rtol=1e-9,
                                       atol=1e-15)


def test_the_inflation_matches_the_rise_and_stays_between_p_and_the_prior():
    rng = np.random.default_rng(34)
    n = 6
    P0 = rng.uniform(0.5, 2.0, n)
    A = rng.standard_normal((n, n)) * 0.3
    P = 0.2 * np.diag(np.sqrt(P0)) @ np.linalg.inv(np.eye(n) + A @ A.T) @ np.diag(np.sqrt(P0))  # < diag(P0)
    phi_t = np.append(rng.standard_normal(n - 1), 1.0)
    r = 0.01
    S = r + phi_t @ P @ phi_t
    beta = inflation_toward_prior(P, P0, phi_t, S, 1.5, 1e-12)
    assert 0 < beta < 1
    P_new = (1 - beta) * P + beta * np.diag(P0)
    assert phi_t @ P_new @ phi_t + r == pytest.approx(1.5 * S, rel=1e-12)  # covariance matching
    assert np.linalg.eigvalsh(P_new - P).min() > -1e-12  # inflated
    assert np.linalg.eigvalsh(np.diag(P0) - P_new).min() > -1e-12  # not beyond the prior
    assert inflation_toward_prior(P, P0, phi_t, S, 1e6, 1e-12) == 1.0  # capped: back to the prior
    assert inflation_toward_prior(P, P0, phi_t, S, 0.9, 1e-12) == 0.0  # no rise
    assert inflation_toward_prior(np.diag(P0), P0, phi_t, S, 5.0, 1e-12) == 0.0  # already at the prior


def test_the_bias_inflation_matches_the_rise_and_stops_at_the_prior():
    rng = np.random.default_rng(42)
    n = 6
    P0 = rng.uniform(0.5, 2.0, n)
    A = rng.standard_normal((n, n)) * 0.3
    P = 0.2 * np.diag(np.sqrt(P0)) @ np.linalg.inv(np.eye(n) + A @ A.T) @ np.diag(np.sqrt(P0))
    S = 0.05
    gamma = bias_inflation(P, P0, S, 1.5, 1e-12)
    assert gamma == pytest.approx(0.5 * S, rel=1e-12)  # S' = S + gamma = 1.5 S
    big = bias_inflation(P, P0, S, 1e6, 1e-12)  # capped where P + gamma e e^T touches the prior
    e = np.eye(n)[-1]
    lam = np.linalg.eigvalsh(np.diag(P0) - P - big * np.outer(e, e))
    assert big < 1e6 * S and abs(lam.min()) < 1e-9 and lam.min() > -1e-12
    assert bias_inflation(P, P0, S, 0.8, 1e-12) == 0.0
    P_w = P.copy()
    P_w[-1, :], P_w[:, -1] = 0.0, 0.0
    P_w[-1, -1] = P0[-1]  # the bias already at its prior, uncorrelated: nothing left to inflate
    assert bias_inflation(P_w, P0, S, 5.0, 1e-12) <= 1e-12


def _step_stream(seed, adapt, n_before=1000, n_after=300, offset=0.04, compiled=False, inflate="prior"):
    """Lag 1, default tracking (1 s = 100 updates); v_x's truth steps by ``offset`` [m/s] (20 noise
    stds) at ``n_before``. Returns the learner and v_x's prediction error [normalised] per update
    after the step (at that update's features, after its update)."""
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    learner = kalman(model, compiled, lag=1, guard=None, extrapolation_power=0.0,
                     adapt_window=0.1 if adapt else None, adapt_false_alarm=1e-4, adapt_inflate=inflate)
    P0 = learner.prior_covariance
    inv_sqrt = np.stack([np.diag(1.0 / np.sqrt(np.diag(p))) for p in P0])
    errors, top = [], 0.0
    for k in range(n_before + n_after):
        x, u = random_transition(rng)
        d = offset if k >= n_before else 0.0
        learner.observe(x, u, noisy_next(model, rng, x, u, offset=d))
        phi_t = np.append(model.features(x, u), 1.0)
        if k % 5 == 0 or n_before <= k < n_before + 30:
            P = learner.covariance
            top = max(top, max(np.linalg.eigvalsh(inv_sqrt[j] @ P[j] @ inv_sqrt[j]).max() for j in range(10)))
            assert min(np.linalg.eigvalsh(P[j]).min() for j in range(10)) > -1e-12
        if k >= n_before:
            truth = learner._theta0[0] @ phi_t + d / model.output_std[0]
            errors.append(abs(learner._theta[0] @ phi_t - truth))
    return learner, np.array(errors), top


def _settled_after(errors, band):
    """Samples after the step from which the error stays within ``band``."""
    outside = np.flatnonzero(errors > band)
    return 0 if outside.size == 0 else int(outside[-1]) + 1


@pytest.mark.parametrize("inflate", ["prior", "bias"])
def test_after_a_step_the_adaptive_filter_reconverges_within_two_windows_and_p_stays_below_the_prior(inflate):
    """Step of 2.0 normalised units (20 noise stds); band 0.3 (3 noise stds, 15 % of the step).
    Adaptive (window 10 updates): settled within 2 windows, 20 samples (measured: 9, the first
    window's end; seeds 35, 40, 41); the fixed filter (steady-state gain 0.01, innovations clipped
    at 3 predicted stds: it ramps at ~0.003 per update) not within 300. P <= P0 (Loewner) throughout."""
    fast, e_fast, top_fast = _step_stream(35, adapt=True, inflate=inflate)
    slow, e_slow, top_slow = _step_stream(35, adapt=False)
    n_fast, n_slow = _settled_after(e_fast, 0.3), _settled_after(e_slow, 0.3)
    assert n_fast <= 20 and n_slow > 100, (n_fast, n_slow)
    assert fast.covariance_inflations >= 1 and fast.innovation_alarms >= fast.covariance_inflations
    assert top_fast <= 1 + 1e-9 and top_slow <= 1 + 1e-9
    assert slow.innovation_tests == 0 and slow.covariance_inflations == 0


def test_on_a_stationary_stream_it_does_not_inflate_beyond_the_stated_rate():
    """The same stream without the step, 3000 updates x 10 outputs at false_alarm 2e-2: alarms per
    test below 4e-2 (the filter's NIS is not exactly chi^2 (P is not the truth's spread), the test
    relative to its own level keeps the rate near its size)."""
    rng = np.random.default_rng(36)
    model = random_model(rng)
    learner = kalman(model, lag=1, guard=None, extrapolation_power=0.0, adapt_window=0.1,
                     adapt_false_alarm=2e-2)
    for _ in range(3000):
        x, u = random_transition(rng)
        learner.observe(x, u, noisy_next(model, rng, x, u))
    assert learner.innovation_tests == 10 * 299
    assert learner.innovation_alarms / learner.innovation_tests < 4e-2
    assert learner.covariance_inflations <= learner.innovation_alarms


def test_the_compiled_and_numpy_twins_agree_with_the_adaptation_on():
    ref, e_ref, _ = _step_stream(37, adapt=True, n_before=300, n_after=100)
    fast, e_fast, _ = _step_stream(37, adapt=True, n_before=300, n_after=100, compiled=True)
    np.testing.assert_allclose(e_fast, e_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=1e-8, atol=1e-14)
    assert (fast.innovation_alarms, fast.covariance_inflations) == (ref.innovation_alarms,
                                                                     ref.covariance_inflations)
    assert ref.covariance_inflations >= 1


def test_reset_clears_the_adaptation_counters():
    learner, _, _ = _step_stream(38, adapt=True, n_before=200, n_after=50)
    assert learner.innovation_tests > 0
    learner.reset()
    assert (learner.innovation_tests, learner.innovation_alarms, learner.covariance_inflations) == (0, 0, 0)
    assert learner.last_nis is None


@pytest.mark.parametrize("kw, field", [({"adapt_window": 0.0}, "adapt_window"),
                                       ({"adapt_window": float("inf")}, "adapt_window"),
                                       ({"adapt_window": 0.1, "adapt_false_alarm": 1.0}, "adapt_false_alarm"),
                                       ({"adapt_baseline": -1.0}, "adapt_baseline"),
                                       ({"adapt_inflate": "weights"}, "adapt_inflate"),
                                       ({"adapt_outputs": "q"}, "adapt_outputs")])
def test_bad_adaptation_arguments_name_the_field(kw, field):
    model = random_model(np.random.default_rng(39))
    with pytest.raises(ValueError, match=field):
        KalmanLastLayer(model, noise_std=NOISE, **kw)


@pytest.mark.parametrize("field, value", [("kalman_adapt_window", 0.0),
                                          ("kalman_adapt_window", float("nan")),
                                          ("kalman_adapt_false_alarm", 0.0),
                                          ("kalman_adapt_false_alarm", 1.0),
                                          ("kalman_adapt_inflate", "all"),
                                          ("kalman_adapt_outputs", "v")])
def test_the_controller_options_check_the_adaptation_fields(field, value):
    from almpc.control.controllers import ActiveLearningOptions

    with pytest.raises(ValueError, match=field):
        ActiveLearningOptions(**{field: value})
    assert ActiveLearningOptions(kalman_adapt_window=0.25).kalman_adapt_window == 0.25


def test_the_v_w_outputs_test_leaves_the_quaternion_outputs_alone():
    """``adapt_outputs="v_w"``: 6 outputs tested per window, and a rise on the quaternion outputs
    alone (noise on q only, 30x after the baseline) neither alarms nor inflates; with "all" it does."""
    counts = {}
    for outputs in ("all", "v_w"):
        rng = np.random.default_rng(43)
        model = random_model(rng)
        learner = kalman(model, lag=1, guard=None, extrapolation_power=0.0, adapt_window=0.1,
                         adapt_outputs=outputs)
        for k in range(400):
            x, u = random_transition(rng)
            x_next = model.step(x, u)
            scale = np.r_[np.ones(3), np.full(4, 30.0 if k >= 300 else 1.0), np.ones(3)]
            x_next[3:] += NOISE[0] * rng.standard_normal(10) * scale
            x_next[6:10] /= np.linalg.norm(x_next[6:10])
            learner.observe(x, u, x_next)
        counts[outputs] = (learner.innovation_tests, learner.innovation_alarms, learner.covariance_inflations)
    assert counts["v_w"][0] == 6 * 39 and counts["all"][0] == 10 * 39
    assert counts["v_w"][1:] == (0, 0) and counts["all"][1] >= 4
