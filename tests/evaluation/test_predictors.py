"""Predictor adapters against independent implementations."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.data.flightlog import FlightLog
from almpc.evaluation.prediction import (
    ConstantVelocityPredictor,
    ContinuousModelPredictor,
    DiscreteModelPredictor,
    PhysicsPredictor,
    bind_step,
)
from almpc.evaluation.rollout import rollout
from almpc.models.mlp import DiscreteTimeMLP
from almpc.systems.nominal import dynamics, rk4_step
from almpc.systems.vehicles import CRAZYFLIE, PAPER_QUADROTOR

from .synthetic import DT, physics_flight


def random_mlp(rng, dt=DT, input_kind="thrust", scale=0.05) -> DiscreteTimeMLP:
    sizes = [14, 16, 8, 10]
    weights = [scale * rng.standard_normal((o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    biases = [scale * rng.standard_normal(o) for o in sizes[1:]]
    return DiscreteTimeMLP(weights, biases, np.zeros(14), np.ones(14), np.zeros(10), np.full(10, 0.01),
                           dt=dt, input_kind=input_kind)


def test_discrete_adapter_matches_model_rollout(rng):
    model = random_mlp(rng)
    flight = physics_flight(rng, T=80)
    starts = np.array([0, 9, 40])
    got = rollout(DiscreteModelPredictor(model), flight.x, flight.u, starts, 30)
    for i, k in enumerate(starts):
        ref = model.rollout(flight.x[k], flight.u[k:k + 30])
        np.testing.assert_allclose(got[i], ref, atol=1e-12)


class NominalAsContinuous:
    """A 'continuous-time model' whose derivative is the nominal physics (an independent path)."""

    input_kind = "thrust"

    def __init__(self, dt):
        self.dt = dt

    def derivative(self, x, u):
        return dynamics(x, u, PAPER_QUADROTOR)


def test_continuous_adapter_with_physics_derivative_equals_physics(rng):
    flight = physics_flight(rng, T=60)
    cont = ContinuousModelPredictor(NominalAsContinuous(DT))
    phys = PhysicsPredictor(PAPER_QUADROTOR, dt=DT)
    x = flight.x[:50]
    np.testing.assert_allclose(cont.step(x, flight.u[:50]), phys.step(x, flight.u[:50]), atol=1e-13)


def test_continuous_substeps_converge_at_fourth_order(rng):
    flight = physics_flight(rng, T=60)
    x, u = flight.x[::5], flight.u[::5] * 1.3  # off-hover: visible dynamics
    model = NominalAsContinuous(0.08)
    ref = ContinuousModelPredictor(model, substeps=64).step(x, u)
    e1 = np.abs(ContinuousModelPredictor(model, substeps=1).step(x, u) - ref).max()
    e2 = np.abs(ContinuousModelPredictor(model, substeps=2).step(x, u) - ref).max()
    assert 10 < e1 / e2 < 22  # 2^4 = 16 for RK4


def test_continuous_time_mlp_uses_its_own_rk4_step(rng):
    from almpc.models.continuous import ContinuousTimeMLP

    sizes = [14, 12, 6]
    weights = [0.1 * rng.standard_normal((o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    m = ContinuousTimeMLP(weights, [0.1 * rng.standard_normal(o) for o in sizes[1:]],
                          np.zeros(14), np.ones(14), np.zeros(6), np.ones(6), dt=DT)
    flight = physics_flight(rng, T=20)
    got = ContinuousModelPredictor(m).step(flight.x, flight.u)
    np.testing.assert_array_equal(got, m.step(flight.x, flight.u))


def test_physics_pwm_inputs_use_the_pwm_map_and_battery_voltage():
    T = 5
    pwm = np.linspace(20000, 50000, 4 * T).reshape(T, 4)
    vbat = np.linspace(4.1, 3.7, T)
    flight = FlightLog(np.arange(T) * DT, np.tile(np.r_[np.zeros(6), 1, 0, 0, 0, np.zeros(3)], (T, 1)), pwm,
                       "pwm", "crazyflie", {"name": "f"})
    flight.extras = {"vbat": vbat}  # set after construction: works with or without the extras field
    plain = PhysicsPredictor(CRAZYFLIE).inputs(flight)
    comp = PhysicsPredictor(CRAZYFLIE, battery_compensation=True).inputs(flight)
    m = CRAZYFLIE.pwm_map
    np.testing.assert_allclose(plain, m.a * pwm**2 + m.b * pwm + m.k, rtol=1e-12)
    np.testing.assert_allclose(comp, plain * vbat[:, None] / m.v_ref, rtol=1e-12)
    with pytest.raises(ValueError, match="pwm_map"):
        PhysicsPredictor(PAPER_QUADROTOR).inputs(flight)


def test_learned_model_refuses_wrong_input_kind_and_dt(rng):
    model = random_mlp(rng, input_kind="pwm")
    flight = physics_flight(rng, T=10)
    with pytest.raises(ValueError, match="'pwm' inputs"):
        DiscreteModelPredictor(model).inputs(flight)
    with pytest.raises(ValueError, match="whole multiple"):
        bind_step(DiscreteModelPredictor(random_mlp(rng, dt=0.015)), 0.01)
    assert bind_step(DiscreteModelPredictor(random_mlp(rng, dt=0.05)), 0.01)[1] == 5
    bound, every = bind_step(ConstantVelocityPredictor(), 0.01)
    assert bound.dt == 0.01 and every == 1
    with pytest.raises(ValueError, match="dt not set"):
        PhysicsPredictor(PAPER_QUADROTOR).step(flight.x, flight.u)


def test_physics_substeps_match_finer_nominal_rk4(rng):
    flight = physics_flight(rng, T=30)
    got = PhysicsPredictor(PAPER_QUADROTOR, dt=DT, substeps=4).step(flight.x, flight.u)
    ref = flight.x
    for _ in range(4):
        ref = rk4_step(ref, flight.u, DT / 4, PAPER_QUADROTOR)
    ref[:, 6:10] /= np.linalg.norm(ref[:, 6:10], axis=1, keepdims=True)
    np.testing.assert_allclose(got, ref, atol=1e-14)


def test_every_model_file_kind_has_its_predictor():
    from almpc.evaluation.prediction import (
        PREDICTOR_OF_KIND,
        ContinuousModelPredictor,
        HistoryModelPredictor,
        learned_predictor,
    )
    from almpc.models.files import KINDS

    assert set(PREDICTOR_OF_KIND) == set(KINDS)
    assert PREDICTOR_OF_KIND["continuous"] is ContinuousModelPredictor
    assert PREDICTOR_OF_KIND["lstm"] is PREDICTOR_OF_KIND["history_mlp"] is HistoryModelPredictor
    with pytest.raises(ValueError, match="kind: expected one of"):
        learned_predictor(object(), "nope", "x")
