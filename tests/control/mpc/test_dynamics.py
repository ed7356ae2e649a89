"""Every Jacobian of the MPC's dynamics against central finite differences and CasADi AD."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from almpc.control.mpc import CasadiDynamics, LearnedDynamics, NominalDynamics
from almpc.control.mpc.dynamics import c_compiler, compose_steps, nominal_jacobians
from almpc.models import symbolic as mlp_symbolic
from almpc.systems import nominal
from almpc.systems.vehicles import CRAZYFLIE, PAPER_QUADROTOR

from .mpc_helpers import random_mlp

FD_EPS = 1e-6


def random_points(rng, M=6, vehicle=PAPER_QUADROTOR):
    X = np.concatenate([rng.normal(size=(M, 3)), rng.normal(size=(M, 3)),
                        rng.normal(size=(M, 4)) * 0.5 + [0.8, 0, 0, 0], rng.normal(size=(M, 3))], axis=1)
    U = rng.uniform(vehicle.thrust_min, vehicle.thrust_max, size=(M, 4))
    return X, U


def finite_differences(fun, X, U, eps=FD_EPS):
    M = X.shape[0]
    A, B = np.zeros((M, 13, 13)), np.zeros((M, 13, 4))
    for i in range(13):
        d = np.zeros(13)
        d[i] = eps
        A[:, :, i] = (fun(X + d, U) - fun(X - d, U)) / (2 * eps)
    for i in range(4):
        d = np.zeros(4)
        d[i] = eps
        B[:, :, i] = (fun(X, U + d) - fun(X, U - d)) / (2 * eps)
    return A, B


@pytest.mark.parametrize("vehicle", [PAPER_QUADROTOR, CRAZYFLIE])
def test_continuous_nominal_jacobian_matches_finite_differences(vehicle):
    X, U = random_points(np.random.default_rng(1), vehicle=vehicle)
    f, Fx, Fu = nominal_jacobians(X, U, vehicle)
    np.testing.assert_allclose(f, nominal.dynamics(X, U, vehicle), atol=1e-12)
    A, B = finite_differences(lambda x, u: nominal.dynamics(x, u, vehicle), X, U)
    scale = max(1.0, np.abs(Fx).max())
    np.testing.assert_allclose(Fx, A, atol=1e-6 * scale)  # FD error ~ eps^2 f''' + roundoff/eps
    np.testing.assert_allclose(Fu, B, atol=1e-6 * max(1.0, np.abs(Fu).max()))


@pytest.mark.parametrize("backend", ["numpy", "jit"])
def test_rk4_jacobian_matches_finite_differences_and_casadi(backend):
    if backend == "jit" and c_compiler() is None:
        pytest.skip("no C compiler for CasADi's JIT")
    X, U = random_points(np.random.default_rng(2))
    dyn = NominalDynamics(PAPER_QUADROTOR, dt=0.05, backend=backend)
    Xn, A, B = dyn.linearize(X, U)
    np.testing.assert_allclose(Xn, nominal.rk4_step(X, U, 0.05, PAPER_QUADROTOR), atol=1e-14)
    A_fd, B_fd = finite_differences(dyn.step, X, U)
    np.testing.assert_allclose(A, A_fd, atol=1e-7)
    np.testing.assert_allclose(B, B_fd, atol=1e-7)
    # the hand-derived numpy Jacobians and CasADi's AD (virtual machine) are independent references
    Xh, Ah, Bh = dyn.linearize_numpy(X, U)
    ref = CasadiDynamics(nominal.discrete_function(PAPER_QUADROTOR, 0.05), 0.05)
    Xc, Ac, Bc = ref.linearize(X, U)
    for Xr, Ar, Br in ((Xh, Ah, Bh), (Xc, Ac, Bc)):
        np.testing.assert_allclose(Xr, Xn, atol=1e-13)
        np.testing.assert_allclose(Ar, A, atol=1e-12)
        np.testing.assert_allclose(Br, B, atol=1e-12)


@pytest.mark.parametrize("position_update", ["euler", "trapezoid"])
@pytest.mark.parametrize("hidden", [(64, 32, 32), (64, 64, 32), (128, 64, 32), (256, 128, 128, 64), (16,)])
def test_learned_jacobian_matches_finite_differences_and_casadi(hidden, position_update):
    model = dataclasses.replace(random_mlp(hidden, seed=3), position_update=position_update)
    dyn = LearnedDynamics(model)
    X, U = random_points(np.random.default_rng(4))
    X[:3, 6] = -np.abs(X[:3, 6]) - 0.1  # both quaternion hemispheres (the canonical-sign branch)
    Xn, A, B = dyn.linearize(X, U)
    np.testing.assert_allclose(Xn, model.step(X, U), atol=1e-14)
    A_fd, B_fd = finite_differences(dyn.step, X, U)
    np.testing.assert_allclose(A, A_fd, atol=1e-8)
    np.testing.assert_allclose(B, B_fd, atol=1e-8)
    F = mlp_symbolic.step_function(model, last_layer_as_parameter=False)
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    jac = ca.Function("j", [x, u], [ca.jacobian(F(x, u), x), ca.jacobian(F(x, u), u)])
    for m in range(X.shape[0]):
        Ja, Jb = (np.asarray(v) for v in jac(X[m], U[m]))
        np.testing.assert_allclose(A[m], Ja, atol=1e-12)
        np.testing.assert_allclose(B[m], Jb, atol=1e-12)


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("position_update", ["euler", "trapezoid"])
@pytest.mark.parametrize("hidden", [(64, 32, 32), (256, 128, 128, 64), (16,)])
def test_compiled_learned_linearization_equals_the_numpy_reference(hidden, position_update, residual):
    model = dataclasses.replace(random_mlp(hidden, seed=11), position_update=position_update,
                                residual=residual)
    dyn = LearnedDynamics(model)
    assert dyn.compiled  # the default
    rng = np.random.default_rng(12)
    W, b = rng.normal(size=model.weights[-1].shape) * 0.3, rng.normal(size=10) * 0.1
    for M in (20, 1):
        X, U = random_points(rng, M=M)
        X[: M // 2, 6] = -np.abs(X[: M // 2, 6]) - 0.1  # both quaternion hemispheres
        got = dyn._linearize_network(X, U, W, b)
        want = dyn._linearize_network_numpy(X, U, W, b)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)  # BLAS summation order only
    dyn.compiled = False  # the switch selects the numpy reference
    np.testing.assert_array_equal(dyn.linearize(X, U, (W, b))[1], want[1])


def test_learned_last_layer_override_is_used():
    model = random_mlp(seed=5)
    rng = np.random.default_rng(6)
    W, b = rng.normal(size=model.weights[-1].shape), rng.normal(size=10)
    X, U = random_points(rng)
    dyn = LearnedDynamics(model)
    Xn, A, _ = dyn.linearize(X, U, (W, b))
    Xr, Ar, _ = LearnedDynamics(model.with_last_layer(W, b)).linearize(X, U)
    np.testing.assert_allclose(Xn, Xr, atol=1e-14)
    np.testing.assert_allclose(A, Ar, atol=1e-14)
    assert np.abs(Xn - dyn.step(X, U)).max() > 1e-3
    with pytest.raises(ValueError, match="last_layer"):
        dyn.linearize(X, U, (W[:, :3], b))


def test_composed_steps_chain_rule_matches_finite_differences():
    model = random_mlp(seed=7, dt=0.01)
    dyn = LearnedDynamics(model)
    X, U = random_points(np.random.default_rng(8))
    Xn, A, B = compose_steps(dyn, X, U, None, 5)
    def five(x, u):
        for _ in range(5):
            x = model.step(x, u)
        return x
    np.testing.assert_allclose(Xn, five(X, U), atol=1e-14)
    A_fd, B_fd = finite_differences(five, X, U)
    np.testing.assert_allclose(A, A_fd, atol=1e-8)
    np.testing.assert_allclose(B, B_fd, atol=1e-8)


def test_casadi_dynamics_validates_its_function():
    x = ca.SX.sym("x", 3)
    with pytest.raises(ValueError, match="CasadiDynamics.function"):
        CasadiDynamics(ca.Function("f", [x], [x]), 0.01)
    with pytest.raises(ValueError, match="CasadiDynamics.dt"):
        CasadiDynamics(nominal.discrete_function(PAPER_QUADROTOR, 0.05), 0.0)
    with pytest.raises(ValueError, match="NominalDynamics.dt"):
        NominalDynamics(PAPER_QUADROTOR, dt=-1.0)
    with pytest.raises(ValueError, match="NominalDynamics.backend"):
        NominalDynamics(PAPER_QUADROTOR, backend="fortran")
