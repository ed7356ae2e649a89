"""The six named controllers: registry, the active-learning step's wiring, L1 hook, validation."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.control.controllers import (
    CONTROLLER_NAMES,
    PAPER_CONTROLLERS,
    ActiveLearningMPC,
    ActiveLearningOptions,
    make_controller,
)
from almpc.control.weighting import uncertainty_weights
from almpc.learning.online import forward_error
from almpc.models.factory import random_discrete_mlp
from almpc.systems.vehicles import PAPER_QUADROTOR
from almpc.trajectories import get_reference

pytestmark = pytest.mark.usefixtures("single_blas_thread")


def hover_state(ref):
    from almpc.flight.setup import initial_state

    return initial_state(PAPER_QUADROTOR, ref)


def test_registry_names_match_the_paper():
    assert PAPER_CONTROLLERS == ("nominal", "nominal_l1", "static", "static_ua", "static_ol", "adaptive")
    assert set(PAPER_CONTROLLERS) | {"geometric"} == set(CONTROLLER_NAMES)


@pytest.mark.parametrize("name, ua, ol", [("static", False, False), ("static_ua", True, False),
                                          ("static_ol", False, True), ("adaptive", True, True)])
def test_learned_controllers_have_the_right_switches(name, ua, ol, model, ref):
    c = make_controller(name, PAPER_QUADROTOR, ref, model=model)
    assert isinstance(c, ActiveLearningMPC)
    assert (c.uncertainty_aware, c.online_learning) == (ua, ol)
    assert c.augment is None


def test_adaptive_step_updates_the_last_layer_and_reweights(model, ref):
    rng = np.random.default_rng(1)
    c = make_controller("adaptive", PAPER_QUADROTOR, ref, model=model)
    x = hover_state(ref)
    c.reset(x)
    W0, b0 = model.last_layer
    for k in range(4):
        c.step(0.01 * k, x + 1e-3 * rng.standard_normal(13) * np.r_[np.ones(6), np.zeros(4), np.ones(3)])
    d = c.diagnostics
    assert np.isfinite(d["forward_error"])
    W, b = c._last_layer
    assert not np.allclose(b, b0)
    np.testing.assert_array_equal(W, c.learner.last_layer[0])
    base = c.config.state_weights
    expected = uncertainty_weights(base, d["Sigma"], max_ratio=c.options.max_ratio,
                                   reference_Sigma=c.options.prior_covariance)
    np.testing.assert_allclose(d["state_weights"], expected, rtol=1e-12)
    assert not np.allclose(d["state_weights"], base)
    assert set(d["timings"]) == {"prediction", "update", "unscented", "mpc", "total"}
    assert d["timings"]["total"] >= d["timings"]["mpc"] > 0


def test_static_keeps_the_offline_model_and_logs_the_forward_error(model, ref):
    c = make_controller("static", PAPER_QUADROTOR, ref, model=model)
    x = hover_state(ref)
    c.reset(x)
    c.step(0.0, x)
    u0 = c.diagnostics["u0"]
    x1 = x.copy()
    x1[3] += 0.01
    c.step(0.01, x1)
    np.testing.assert_array_equal(c._last_layer[1], model.last_layer[1])
    assert c.diagnostics["forward_error"] == pytest.approx(forward_error(model, x, u0, x1), rel=1e-12)
    np.testing.assert_array_equal(c.diagnostics["state_weights"], c.config.state_weights)


def test_model_step_must_be_a_multiple_of_the_control_period(ref):
    m = random_discrete_mlp(np.random.default_rng(2), hidden_sizes=(8,), dt=0.015)
    with pytest.raises(ValueError, match="model.dt"):
        make_controller("static", PAPER_QUADROTOR, ref, model=m, control_dt=0.01)


def test_a_coarser_model_learns_from_transitions_k_steps_apart(ref):
    m = random_discrete_mlp(np.random.default_rng(3), hidden_sizes=(8,), dt=0.05, last_scale=0.1)
    c = make_controller("static_ol", PAPER_QUADROTOR, ref, model=m, control_dt=0.01)
    x = hover_state(ref)
    c.reset(x)
    for k in range(5):
        c.step(0.01 * k, x)
        assert np.isnan(c.diagnostics["forward_error"])
    c.step(0.05, x)
    assert np.isfinite(c.diagnostics["forward_error"])


def test_learned_controllers_need_a_model(ref):
    with pytest.raises(ValueError, match="model"):
        make_controller("adaptive", PAPER_QUADROTOR, ref)
    with pytest.raises(ValueError, match="controller"):
        make_controller("pid", PAPER_QUADROTOR, ref)


def test_options_are_validated():
    with pytest.raises(ValueError, match="learner"):
        ActiveLearningOptions(learner="adam")
    with pytest.raises(ValueError, match="epistemic"):
        ActiveLearningOptions(learner="sgd", epistemic=True)
    with pytest.raises(ValueError, match="estimate_std"):
        ActiveLearningOptions(estimate_std=(1.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="guard_rails"):
        ActiveLearningOptions(guard_rails="no")
    for learner in ("sgd", "kalman"):  # SGD's fields are checked whatever the learner
        for bad in (0.0, -1.0, float("nan"), float("inf")):
            with pytest.raises(ValueError, match="lr: expected a finite number > 0"):
                ActiveLearningOptions(learner=learner, lr=bad)
        for bad in (0, 2.5, True):
            with pytest.raises(ValueError, match="batch_size: expected an integer >= 1"):
                ActiveLearningOptions(learner=learner, batch_size=bad)
    assert ActiveLearningOptions().guard_rails is True
    np.testing.assert_allclose(np.diag(ActiveLearningOptions(estimate_std=(1, 2, 3, 4)).prior_covariance),
                               np.repeat([1.0, 4.0, 9.0, 16.0], 3))


def test_rls_with_epistemic_covariance_runs(model, ref):
    opts = ActiveLearningOptions(learner="rls", epistemic=True)
    c = make_controller("adaptive", PAPER_QUADROTOR, ref, model=model, options=opts)
    x = hover_state(ref)
    c.reset(x)
    c.step(0.0, x)
    c.step(0.01, x)
    assert np.all(np.isfinite(c.diagnostics["state_weights"]))


@pytest.mark.parametrize("compiled", [True, False])
def test_epistemic_with_a_zero_posterior_is_the_aleatoric_only_controller_exactly(model, ref, compiled):
    x = hover_state(ref)
    weights = {}
    for epistemic in (False, True):
        opts = ActiveLearningOptions(learner="rls", epistemic=epistemic, compiled=compiled)
        c = make_controller("adaptive", PAPER_QUADROTOR, ref, model=model, options=opts)
        if epistemic:  # P = 0: the learner is certain of its last layer
            c.learner.epistemic_covariance = lambda phi: np.zeros((10, 10))
        c.reset(x)
        for k in range(3):
            c.step(0.01 * k, x + 1e-3 * k)
        weights[epistemic] = (c.diagnostics["state_weights"], c.diagnostics["Sigma"])
    assert np.array_equal(weights[True][0], weights[False][0])
    assert np.array_equal(weights[True][1], weights[False][1])


def test_epistemic_inflates_the_propagated_covariance(model, ref):
    x = hover_state(ref)
    sigmas = {}
    for epistemic in (False, True):
        c = make_controller("static_ua", PAPER_QUADROTOR, ref, model=model,
                            options=ActiveLearningOptions(learner="rls", epistemic=epistemic))
        c.reset(x)
        c.step(0.0, x)
        sigmas[epistemic] = np.diag(c.diagnostics["Sigma"])
    # velocity, attitude and rates carry the posterior; the position (Euler update) does not
    assert np.all(sigmas[True][3:] > sigmas[False][3:])
    np.testing.assert_allclose(sigmas[True][:3], sigmas[False][:3], rtol=1e-9)


def test_nominal_l1_exposes_the_plant_hook(ref):
    c = make_controller("nominal_l1", PAPER_QUADROTOR, ref)
    assert callable(c.augment)
    x = hover_state(ref)
    c.reset(x)
    c.step(0.0, x)
    thrusts = c.augment(0.0, x, np.full(4, PAPER_QUADROTOR.hover_thrust))
    assert np.shape(thrusts) == (4,) and np.all(np.isfinite(thrusts))
    assert make_controller("nominal", PAPER_QUADROTOR, ref).augment is None


def test_the_learner_pairs_transitions_with_the_delayed_input(model, ref):
    opts = ActiveLearningOptions(input_delay_steps=2)
    c = make_controller("static", PAPER_QUADROTOR, ref, model=model, options=opts)
    x = hover_state(ref)
    c.reset(x)
    states = [x + 1e-3 * k for k in range(5)]
    sent = []
    for k, xk in enumerate(states):
        c.step(0.01 * k, xk)
        sent.append(c.diagnostics["u0"])
        if k < 2:
            assert np.isnan(c.diagnostics["forward_error"])
    # at step 4: transition x_3 -> x_4 driven by the input sent at step 3 - 2 = 1
    expected = forward_error(model, states[3], sent[1], states[4])
    assert c.diagnostics["forward_error"] == pytest.approx(expected, rel=1e-12)


def test_the_learner_pairs_transitions_with_the_measured_input_when_reported(model, ref):
    """With observe_applied_input, x_{t-1} -> x_t is paired with the thrusts sent during step t-1."""
    c = make_controller("static", PAPER_QUADROTOR, ref, model=model,
                        options=ActiveLearningOptions(input_delay_steps=2))
    x = hover_state(ref)
    c.reset(x)
    states = [x + 1e-3 * k for k in range(4)]
    applied = [np.full(4, 0.55 + 0.01 * k) for k in range(4)]
    for k, xk in enumerate(states):
        c.step(0.01 * k, xk)
        if k == 0:
            assert np.isnan(c.diagnostics["forward_error"])
        else:  # measured inputs need no delay alignment: ready after one step
            expected = forward_error(model, states[k - 1], applied[k - 1], xk)
            assert c.diagnostics["forward_error"] == pytest.approx(expected, rel=1e-12)
        c.observe_applied_input(applied[k])
    with pytest.raises(ValueError, match="thrusts"):
        c.observe_applied_input(np.full(3, 0.5))


def test_compiled_and_numpy_paths_give_the_same_controller(model, ref):
    x = hover_state(ref)
    rng = np.random.default_rng(5)
    outs = []
    for compiled in (True, False):
        c = make_controller("adaptive", PAPER_QUADROTOR, ref, model=model,
                            options=ActiveLearningOptions(compiled=compiled))
        c.reset(x)
        local = np.random.default_rng(5)
        for k in range(6):
            c.step(0.01 * k, x + local.normal(size=13) * np.r_[[1e-3] * 6, [0.0] * 4, [1e-2] * 3])
        outs.append((c.diagnostics["Sigma"], c.diagnostics["state_weights"], c.learner.last_layer[0],
                     c.diagnostics["u0"]))
    del rng
    np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(outs[0][1], outs[1][1], rtol=1e-6)
    np.testing.assert_allclose(outs[0][2], outs[1][2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(outs[0][3], outs[1][3], rtol=1e-6, atol=1e-9)


def test_grid_reference_equals_direct_planning_on_and_off_the_grid():
    from almpc.control.controllers import GridReference
    from almpc.trajectories.flatness import FlatnessPlanner

    circle = get_reference("circle", vehicle=PAPER_QUADROTOR)
    cached = GridReference(PAPER_QUADROTOR, circle, grid=0.01, block=16)
    planner = FlatnessPlanner(PAPER_QUADROTOR)
    for t in (0.0, 0.01, 0.37, 0.02, 5.0, 0.123456):  # forward, backward, far ahead, off the grid
        times = t + 0.05 * np.arange(21)
        x, u = cached(times)
        x_ref, u_ref = planner.plan(circle, times)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)


def test_the_flight_setup_takes_the_ut_prior_and_delays_from_the_scenario_flown():
    """One set of defaults (almpc sim took them from the 'default' scenario whatever it flew)."""
    from almpc.flight import FlightSetup, build

    c = build(FlightSetup("static_ua", "payload", "circle")).controller
    assert c.options.input_delay_steps == 2 and c.options.estimate_std == (5e-4, 5e-3, 3e-3, 1e-2)
    c2 = build(FlightSetup("static", "ideal", "circle")).controller
    assert c2.options.input_delay_steps == 0 and c2.options.estimate_std == (1e-6,) * 4


def test_the_kalman_learner_is_selectable_and_its_options_are_validated():
    from almpc.control.controllers import ActiveLearningOptions, kalman_noise_of
    from almpc.learning.online import KalmanLastLayer

    opt = ActiveLearningOptions(learner="kalman", epistemic=True)
    # no noise given: the estimate noise over one transition (sqrt 2 times each block's std)
    v, theta, w = kalman_noise_of(opt)
    assert (v, theta, w) == pytest.approx(tuple(np.sqrt(2) * np.asarray(opt.estimate_std)[1:]), rel=1e-15)
    assert kalman_noise_of(opt.replace(kalman_noise_std=(0.1, 0.2, 0.3))) == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="kalman_noise_std"):
        ActiveLearningOptions(learner="kalman", kalman_noise_std=(0.1, 0.0, 0.3))
    with pytest.raises(ValueError, match="epistemic"):
        ActiveLearningOptions(learner="sgd", epistemic=True)
    for field, bad in (("kalman_clip", -1.0), ("kalman_memory", 0.0), ("kalman_tracking_time", float("inf")),
                       ("kalman_prior_std", 0.0), ("kalman_weight_fraction", 2.0),
                       ("kalman_noise_window", -1.0), ("kalman_gain_lock", "some"),
                       ("kalman_gain_trust", 0.0),
                       ("kalman_extrapolation_power", -0.5), ("kalman_extrapolation_power", float("nan"))):
        with pytest.raises(ValueError, match=field):
            ActiveLearningOptions(learner="kalman", **{field: bad})
    from almpc.flight import FlightSetup, build
    from almpc.flight.setup import offline_one_step_rmse
    from almpc.systems.vehicles import PAPER_QUADROTOR

    flight = build(FlightSetup("static_ol", "default", "hover", learner="kalman"))
    learner = flight.controller.learner
    assert isinstance(learner, KalmanLastLayer) and learner.lag == 5
    assert learner.extrapolation_power == 2.0  # the option's default reaches the learner
    assert ActiveLearningOptions().kalman_gain_trust == 3.0 and learner.gain_trust == 3.0  # so does this one
    assert learner.gain_lock == "none"
    # build() takes the measurement noise from the model file's offline validation RMSEs
    v, theta, w = offline_one_step_rmse(PAPER_QUADROTOR, None)
    std = flight.model.output_std
    assert learner.noise_floor[0] == pytest.approx(5 * (v / std[0]) ** 2, rel=1e-12)
    assert learner.noise_floor[9] == pytest.approx(5 * (w / std[9]) ** 2, rel=1e-12)


def test_the_kalman_noise_comes_from_the_model_file_also_for_a_model_passed_in_memory():
    """Experiments load the model once and pass it to every flight: the Kalman learner's noise is
    still the file's validation error when the model is the file's; another model gets none."""
    from almpc.flight import FlightSetup, build
    from almpc.flight.setup import load_learned_model, offline_one_step_rmse
    from almpc.systems.vehicles import get_vehicle

    vehicle = get_vehicle("paper250")
    setup = FlightSetup("adaptive", "default", "hover", duration=1.0, learner="kalman")
    expected = offline_one_step_rmse(vehicle, None)
    assert expected is not None
    model = load_learned_model(vehicle, None)
    assert build(setup).controller.options.kalman_noise_std == expected
    assert build(setup, model).controller.options.kalman_noise_std == expected
    W, b = model.last_layer
    other = model.with_last_layer(W * 1.01, b)
    assert build(setup, other).controller.options.kalman_noise_std is None
