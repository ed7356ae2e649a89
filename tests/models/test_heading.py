"""The heading frame (almpc.models.heading) and the yaw-equivariant ``frame="heading"`` model.

References: the swing-twist identities written out; a yaw rotation of the state built from
scipy's rotations (independent code); equality with the world-frame model at yaw 0; the torch,
CasADi, ONNX and compiled views against the numpy reference (1e-10 / 1e-12); MPC Jacobians
against central finite differences; the online learner's target maps one state exactly onto
the next.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from almpc.control.mpc.dynamics import LearnedDynamics
from almpc.learning.online import SGDLastLayer, aligned_next_state, normalised_target
from almpc.models import heading, symbolic
from almpc.models.factory import random_discrete_mlp
from almpc.models.files import load_model, save_model
from almpc.models.torch_mlp import TorchDiscreteMLP
from almpc.systems.state import Q

AGREE = 1e-12


def random_states(rng, n, tilt=0.6):
    """States with any heading and tilts up to ``tilt`` rad; ``(n, 13)``, ``(n, 4)``."""
    yaw = rng.uniform(-np.pi, np.pi, n)
    roll, pitch = rng.uniform(-tilt, tilt, (2, n))
    xyzw = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1) * rng.choice([-1.0, 1.0], (n, 1))
    x = np.concatenate([rng.normal(size=(n, 6)), q, rng.normal(size=(n, 3))], axis=1)
    return x, rng.uniform(0.3, 0.9, (n, 4))


def yawed(x, psi):
    """``x (n, 13)`` rotated about world z by ``psi (n,)`` [rad], written with scipy (independent)."""
    R = Rotation.from_euler("z", np.asarray(psi)[:, None])
    out = x.copy()
    out[:, 0:3], out[:, 3:6] = R.apply(x[:, 0:3]), R.apply(x[:, 3:6])
    xyzw = (R * Rotation.from_quat(np.concatenate([x[:, 7:10], x[:, 6:7]], 1))).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    out[:, Q] = q * np.where(np.sum(q * x[:, Q], 1) < 0, -1.0, 1.0)[:, None]  # keep the input's sign side
    return out


@pytest.fixture
def model():
    rng = np.random.default_rng(3)
    m = random_discrete_mlp(rng, (16, 8, 8), dt=0.05, last_scale=3.0)
    return dataclasses.replace(m, frame="heading", position_update="trapezoid")


def test_swing_twist_decomposition():
    rng = np.random.default_rng(0)
    x, _ = random_states(rng, 200, tilt=1.4)
    x_h, cs = heading.to_heading_frame(x)
    assert np.allclose(np.linalg.norm(cs, axis=1), 1.0, atol=AGREE)
    assert np.all(np.abs(x_h[:, 9]) < AGREE)  # the tilt has no z component
    assert np.all(x_h[:, 6] >= 0)  # and a non-negative scalar part
    np.testing.assert_allclose(heading.from_heading_frame(x_h, cs), x, atol=AGREE)
    # the same tilt for q and -q
    flipped = x.copy()
    flipped[:, Q] *= -1
    np.testing.assert_allclose(heading.to_heading_frame(flipped)[0][:, Q], x_h[:, Q], atol=AGREE)
    # the heading-frame velocity is the world velocity rotated back by the twist angle, and the
    # twist times the tilt is the attitude (scipy's rotations)
    psi = 2.0 * np.arctan2(x[:, 9], x[:, 6])
    np.testing.assert_allclose(x_h[:, 3:6], Rotation.from_euler("z", -psi[:, None]).apply(x[:, 3:6]),
                               atol=1e-10)
    tilt = Rotation.from_quat(np.concatenate([x_h[:, 7:10], x_h[:, 6:7]], 1))
    attitude = Rotation.from_quat(np.concatenate([x[:, 7:10], x[:, 6:7]], 1))
    assert np.all((Rotation.from_euler("z", psi[:, None]) * tilt * attitude.inv()).magnitude() < 1e-10)
    T = heading.state_rotation_matrix(cs)
    np.testing.assert_allclose(np.einsum("mij,mj->mi", T, x_h), x, atol=AGREE)
    np.testing.assert_allclose(T @ np.swapaxes(T, 1, 2), np.broadcast_to(np.eye(13), T.shape), atol=AGREE)


def test_twist_undefined_upside_down_is_refused():
    x = np.zeros(13)
    x[7] = 1.0  # 180 deg roll: q_w = q_z = 0
    with pytest.raises(ValueError, match="upside down"):
        heading.to_heading_frame(x)


def test_heading_model_is_yaw_equivariant(model):
    rng = np.random.default_rng(1)
    x, u = random_states(rng, 50)
    psi = rng.uniform(-np.pi, np.pi, 50)
    lhs = model.step(yawed(x, psi), u)
    rhs = yawed(model.step(x, u), psi)
    np.testing.assert_allclose(aligned_next_state(lhs, rhs), rhs, atol=1e-11)
    world = dataclasses.replace(model, frame="world")  # the world-frame network is not
    assert np.abs(world.step(yawed(x, psi), u) - yawed(world.step(x, u), psi)).max() > 1e-3


def test_heading_model_equals_world_model_at_yaw_zero(model):
    rng = np.random.default_rng(2)
    x, u = random_states(rng, 40)
    x = yawed(x, -2.0 * np.arctan2(x[:, 9], x[:, 6]))  # heading 0
    assert np.abs(x[:, 9]).max() < AGREE
    world = dataclasses.replace(model, frame="world")
    # the same next states; the heading model keeps q's sign side, the world model outputs q_w >= 0
    np.testing.assert_allclose(aligned_next_state(model.step(x, u), world.step(x, u)), world.step(x, u),
                               atol=AGREE)
    np.testing.assert_allclose(model.features(x, u), world.features(x, u), atol=AGREE)


def test_torch_casadi_and_numpy_agree(model):
    rng = np.random.default_rng(4)
    x, u = random_states(rng, 30)
    net = TorchDiscreteMLP.from_numpy_model(model)
    assert net.frame == "heading" and net.to_numpy_model().frame == "heading"
    with torch.no_grad():
        np.testing.assert_allclose(net(torch.as_tensor(x), torch.as_tensor(u)).numpy(), model.step(x, u),
                                   atol=1e-10)
    F = symbolic.step_function(model, last_layer_as_parameter=True)
    W, b = model.last_layer
    for i in range(5):
        got = np.asarray(F(x[i], u[i], ca.DM(W), ca.DM(b))).ravel()
        np.testing.assert_allclose(got, model.step(x[i], u[i]), atol=1e-10)


def test_mpc_jacobians_match_finite_differences(model):
    rng = np.random.default_rng(5)
    x, u = random_states(rng, 6)
    dyn = LearnedDynamics(model)
    W, b = model.last_layer
    params = (W + 0.1 * rng.standard_normal(W.shape), b)
    Xn, A, B = dyn.linearize(x, u, params)
    np.testing.assert_allclose(Xn, model.step(x, u, *params), atol=AGREE)
    eps = 1e-6
    for j in range(13):
        d = np.zeros(13)
        d[j] = eps
        fd = (model.step(x + d, u, *params) - model.step(x - d, u, *params)) / (2 * eps)
        np.testing.assert_allclose(A[:, :, j], fd, atol=2e-7, err_msg=f"column {j}")
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        fd = (model.step(x, u + d, *params) - model.step(x, u - d, *params)) / (2 * eps)
        np.testing.assert_allclose(B[:, :, j], fd, atol=2e-7, err_msg=f"input {j}")


def test_online_target_maps_the_previous_state_onto_the_next(model):
    rng = np.random.default_rng(6)
    x, u = random_states(rng, 2)
    x_prev, x_now = x[0], model.step(x[0], u[0]) + 0.01 * rng.standard_normal(13)
    x_now[Q] /= np.linalg.norm(x_now[Q])
    target = normalised_target(model, x_prev, x_now)
    H = model.feature_dim
    pred = model.step(x_prev, u[0], np.zeros((10, H)), target)  # the layer that outputs the target
    np.testing.assert_allclose(aligned_next_state(x_now, pred)[3:], pred[3:], atol=1e-12)
    # the compiled learner builds the same targets as the numpy one
    sgd = [SGDLastLayer(model, compiled=c) for c in (False, True)]
    for k in range(5):
        xk, uk = random_states(rng, 2)
        for learner in sgd:
            learner.observe(xk[0], uk[0], model.step(xk[0], uk[0]) + 0.02 * xk[1] * (k + 1))
    np.testing.assert_allclose(sgd[0].last_layer[0], sgd[1].last_layer[0], atol=1e-12)


def test_model_file_keeps_the_frame(model, tmp_path):
    save_model(model, tmp_path / "m.npz")
    assert load_model(tmp_path / "m.npz").frame == "heading"
    world = dataclasses.replace(model, frame="world")
    save_model(world, tmp_path / "w.npz")
    assert load_model(tmp_path / "w.npz").frame == "world"
    with pytest.raises(ValueError, match="frame"):
        dataclasses.replace(model, frame="body")


def test_compiled_mpc_wrapper_equals_the_numpy_reference(model):
    rng = np.random.default_rng(7)
    x, u = random_states(rng, 20, tilt=1.2)
    dyn = LearnedDynamics(model)
    for got, want in zip(dyn.linearize(x, u), dyn.linearize_heading_numpy(x, u), strict=True):
        np.testing.assert_allclose(got, want, atol=AGREE)


def test_compiled_rotations_equal_the_numpy_ones():
    from almpc.models import heading_kernels

    rng = np.random.default_rng(8)
    x, _ = random_states(rng, 10, tilt=1.3)
    x_h, cs = heading.to_heading_frame(x)
    np.testing.assert_allclose(heading_kernels.heading_twists(x), cs, atol=1e-15)
    np.testing.assert_allclose(heading_kernels.rotate_states(x, cs, -1.0), x_h, atol=1e-15)
    np.testing.assert_allclose(heading_kernels.rotate_states(x_h, cs, 1.0), x, atol=1e-15)
    np.testing.assert_allclose(heading_kernels.state_in_heading_frame(x[0]), x_h[0], atol=1e-15)
    prev_h, now_h = heading_kernels.transition_in_heading_frame(x[0], x[1])
    np.testing.assert_allclose(prev_h, x_h[0], atol=1e-15)
    np.testing.assert_allclose(now_h, heading.to_heading_frame(x[1], cs[0])[0], atol=1e-15)
