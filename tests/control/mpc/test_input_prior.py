"""InputPriorDynamics: the rigid body's input path on a learned model (docs/models.md, "The input path
of a model trained on real logs"). References: central finite differences of the step, the CasADi
view, the rigid body's allocation, and a short Crazyflie flight that crashes without it."""

import numpy as np
import pytest

from almpc.control.controllers import ActiveLearningOptions, resolve_input_prior
from almpc.control.mpc import InputPriorDynamics, LearnedDynamics
from almpc.models import shipped_model
from almpc.models.factory import random_discrete_mlp
from almpc.systems.vehicles import get_vehicle

CF = get_vehicle("crazyflie")


def _tilted_states(rng, M):
    X = np.zeros((M, 13))
    X[:, 3:6] = rng.normal(0, 0.3, (M, 3))
    q = np.concatenate([np.ones((M, 1)), rng.normal(0, 0.15, (M, 3))], axis=1)
    X[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    X[:, 10:13] = rng.normal(0, 0.5, (M, 3))
    return X


def _models():
    rng = np.random.default_rng(3)
    trapezoid = random_discrete_mlp(rng, (16, 16), dt=0.01, vehicle="crazyflie")
    trapezoid = type(trapezoid)(**{**trapezoid.__dict__, "position_update": "trapezoid"})
    return [shipped_model("crazyflie", "discrete"), trapezoid]


@pytest.fixture(params=[0, 1], ids=["shipped_crazyflie_heading", "random_world_trapezoid"])
def prior(request):
    return InputPriorDynamics(LearnedDynamics(_models()[request.param]), CF)


def _inputs(prior, rng, M, where):
    lo, hi = prior.band
    c = {"inside": rng.uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), M),
         "above": rng.uniform(hi * 1.05, hi * 1.4, M), "below": rng.uniform(0.5 * lo, 0.95 * lo, M)}[where]
    return c[:, None] + rng.normal(0, 0.004, (M, 4))


@pytest.mark.parametrize("where", ["inside", "above", "below"])
def test_jacobians_match_central_differences(prior, where):
    rng = np.random.default_rng(0)
    X, U = _tilted_states(rng, 4), None
    U = _inputs(prior, rng, 4, where)
    Xn, A, B = prior.linearize(X, U)
    np.testing.assert_allclose(Xn, prior.step(X, U), rtol=0, atol=1e-12)
    h = 1e-6
    for j in range(13):
        d = np.zeros(13)
        d[j] = h
        fd = (prior.step(X + d, U) - prior.step(X - d, U)) / (2 * h)
        np.testing.assert_allclose(A[:, :, j], fd, rtol=1e-5, atol=1e-6, err_msg=f"A column {j}")
    hu = 1e-7  # [N]; the band edges are >= 5 % of the thrust away
    for j in range(4):
        d = np.zeros(4)
        d[j] = hu
        fd = (prior.step(X, U + d) - prior.step(X, U - d)) / (2 * hu)
        np.testing.assert_allclose(B[:, :, j], fd, rtol=1e-5, atol=1e-4, err_msg=f"B column {j}")


def test_casadi_view_equals_numpy(prior):
    rng = np.random.default_rng(1)
    F = prior.casadi_step()
    W, b = prior.default_params()
    for where in ("inside", "above", "below"):
        X, U = _tilted_states(rng, 3), _inputs(prior, rng, 3, where)
        Xn = prior.step(X, U)
        for m in range(3):
            np.testing.assert_allclose(np.asarray(F(X[m], U[m], W, b)).ravel(), Xn[m], rtol=0, atol=1e-10)


def test_torque_path_is_the_rigid_bodys_and_collective_beyond_the_band():
    prior = InputPriorDynamics(LearnedDynamics(shipped_model("crazyflie", "discrete")), CF)
    x = np.zeros((1, 13))
    x[0, 6] = 1.0
    dt = prior.dt
    torque_response = dt * CF.allocation_matrix[1:4] / CF.inertia[:, None]   # rad/s per N over one step
    # inside the band: the differential part (columns minus their mean) is the rigid body's; the
    # network keeps its response to the collective thrust (the same in every column)
    _, _, B = prior.linearize(x, np.full((1, 4), np.mean(prior.band)))
    differential = B[0, 10:13] - B[0, 10:13].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(differential, torque_response, rtol=1e-12, atol=1e-9)
    _, _, B = prior.linearize(x, np.full((1, 4), 1.3 * CF.mass * 9.81 / 4))   # +30 % mass: above the band
    np.testing.assert_allclose(B[0, 10:13], torque_response, rtol=1e-12, atol=1e-9)
    # beyond the band the collective thrust acts as on the rigid body: dv_z / dT_i = dt / m at level attitude
    np.testing.assert_allclose(B[0, 5], dt / CF.mass, rtol=1e-12)
    # the torque path of the network alone is what the data left: 2-20 % of the rigid body's
    _, _, B_net = LearnedDynamics(prior.model).linearize(x, np.full((1, 4), np.mean(prior.band)))
    ratio = np.abs(B_net[0, 10:13]).max() / np.abs(torque_response).max()
    assert ratio < 0.25


def test_auto_prior_follows_the_model_and_bad_values_are_refused():
    assert resolve_input_prior("auto", shipped_model("crazyflie", "discrete")) == "rigid_body"
    assert resolve_input_prior("auto", shipped_model("paper250", "discrete")) == "none"
    assert resolve_input_prior("none", shipped_model("crazyflie", "discrete")) == "none"
    with pytest.raises(ValueError, match="input_prior"):
        ActiveLearningOptions(input_prior="physics")
    with pytest.raises(ValueError, match="band_std"):
        InputPriorDynamics(LearnedDynamics(shipped_model("crazyflie", "discrete")), CF, band_std=0.0)


def test_crazyflie_heavy_hover_that_crashed_now_completes():
    """Adaptive, +30 % mass hover, seed 0: the network alone crashes at 2.97 s (ground contact; the
    learned collective response extrapolates 8 stds beyond the logged thrusts)."""
    from almpc.flight import FlightSetup, fly

    def flight(prior):
        return fly(FlightSetup("adaptive", "heavy", "hover", vehicle="crazyflie", duration=3.5, seed=0,
                               options={"input_prior": prior}))

    before, after = flight("none"), flight("auto")
    assert before.status == "crashed"
    assert after.status == "completed" and after.counters["mpc_success"] == 350
    assert after.position_rmse_m < 0.05


@pytest.mark.parametrize(("vehicle", "prior", "expected"), [
    ("paper250", "auto", LearnedDynamics), ("crazyflie", "auto", InputPriorDynamics),
    ("crazyflie", "none", LearnedDynamics), ("paper250", "rigid_body", InputPriorDynamics)])
def test_the_controllers_plan_with_the_resolved_dynamics(vehicle, prior, expected):
    """"auto" leaves the paper250 controllers on the network alone (their flights bit-identical to
    before the prior existed); the shipped Crazyflie model gets the rigid body's input path."""
    from almpc.control.controllers import make_controller
    from almpc.trajectories import get_reference

    veh = get_vehicle(vehicle)
    ctrl = make_controller("adaptive", veh, get_reference("hover", vehicle=veh),
                           model=shipped_model(vehicle, "discrete"),
                           options=ActiveLearningOptions(input_prior=prior))
    assert type(ctrl.solver.dynamics) is expected


def test_network_transition_is_the_target_the_planned_step_is_fitted_to(prior):
    """The planned step's error on an observed transition equals the network's error on its
    ``network_transition`` (to round-off), whose input is the clipped collective on every rotor."""
    rng = np.random.default_rng(5)
    X = _tilted_states(rng, 6)
    for where in ("inside", "above", "below"):
        U = _inputs(prior, rng, 6, where)
        X_next = X + rng.normal(0, 0.05, X.shape)
        for x, u, x_next in zip(X, U, X_next, strict=True):
            u_bar, target = prior.network_transition(x, u, x_next)
            assert np.all(u_bar == u_bar[0])
            assert u_bar[0] == pytest.approx(np.clip(u.mean(), *prior.band), abs=1e-15)
            np.testing.assert_allclose(prior.learned.step(x[None], u_bar[None])[0] - target,
                                       prior.step(x[None], u[None])[0] - x_next, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(target[6:10], x_next[6:10])  # the rigid part has no q rows


def _observed(setup):
    """The (x, u, x_next) the flight's learner was offered."""
    from almpc.flight import build, fly

    flight = build(setup)
    seen, observe = [], flight.controller.learner.observe

    def spy(x, u, x_next, **kw):
        seen.append((np.array(x), np.array(u), np.array(x_next)))
        return observe(x, u, x_next, **kw)

    flight.controller.learner.observe = spy
    return fly(setup, flight=flight), seen


def test_the_learner_learns_the_planned_model_only_when_asked_and_only_with_the_prior():
    from almpc.flight import FlightSetup

    def setup(vehicle, planned):
        return FlightSetup("adaptive", "default", "circle", vehicle=vehicle, duration=0.5, seed=0,
                           options={"learn_planned_model": planned})

    # the Crazyflie (prior on): equal-rotor clipped inputs and the target less the rigid part
    record, seen = _observed(setup("crazyflie", True))
    assert record.completed and len(seen) > 30
    dynamics = InputPriorDynamics(LearnedDynamics(shipped_model("crazyflie", "discrete")), CF)
    lo, hi = dynamics.band
    for _, u, _ in seen:
        assert np.all(u == u[0]) and lo <= u[0] <= hi
    _, raw = _observed(setup("crazyflie", False))
    assert max(np.ptp(u) for _, u, _ in raw) > 1e-4  # the applied thrusts differ per rotor
    # paper250 (no prior): the option changes nothing, bit for bit
    a, b = (_observed(setup("paper250", p))[0] for p in (False, True))
    np.testing.assert_array_equal(a.x_true, b.x_true)
    np.testing.assert_array_equal(a.u_applied, b.u_applied)
    with pytest.raises(ValueError, match="learn_planned_model"):
        ActiveLearningOptions(learn_planned_model="yes")
