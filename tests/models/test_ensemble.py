"""Ensembles merged into one network (almpc.models.ensemble, `almpc ensemble`): the merged model's
network output equals the mean of the members' (each in its own normalisation) to 1e-12, its step
is the members' mean v and w, its CasADi view matches numpy, and members that do not fit are
refused naming the field."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from almpc.cli import main as cli_main
from almpc.models import symbolic
from almpc.models.ensemble import mean_network_output, merge_discrete
from almpc.models.files import load_model, read_header, save_model
from almpc.models.residual_physics import ResidualPhysicsMLP

from .test_mlp_reference import make_model, random_states

AGREE = 1e-12


def _members(seed=0, k=3, **kw):
    rng = np.random.default_rng(seed)
    return [make_model(rng, hidden=(12, 8, 8), **kw) for _ in range(k)]


@pytest.mark.parametrize("frame", ["world", "heading"])
@pytest.mark.parametrize("residual", [True, False])
def test_merged_output_is_the_members_mean(frame, residual):
    members = [dataclasses.replace(m, frame=frame) for m in _members(residual=residual)]
    merged = merge_discrete(members)
    x, u = random_states(np.random.default_rng(5), 64)
    phi = merged.features(x, u)
    out = (phi @ merged.weights[-1].T + merged.biases[-1]) * merged.output_std + merged.output_mean
    np.testing.assert_allclose(out, mean_network_output(members, x, u), rtol=0, atol=AGREE)
    assert merged.hidden_sizes == (36, 24, 24)
    assert merged.feature_dim == 24


def test_merged_step_predicts_the_members_mean_velocity_and_rate():
    members = _members(seed=1, k=2)
    merged = merge_discrete(members)
    x, u = random_states(np.random.default_rng(6), 32)
    steps = np.stack([m.step(x, u) for m in members])
    nxt = merged.step(x, u)
    np.testing.assert_allclose(nxt[:, 3:6], steps[:, :, 3:6].mean(0), atol=AGREE)    # v'
    np.testing.assert_allclose(nxt[:, 10:13], steps[:, :, 10:13].mean(0), atol=AGREE)  # w'
    np.testing.assert_allclose(nxt[:, 0:3], steps[:, :, 0:3].mean(0), atol=AGREE)    # p' (Euler: same)
    np.testing.assert_allclose(np.linalg.norm(nxt[:, 6:10], axis=1), 1.0, atol=1e-12)


def test_one_member_merges_to_itself():
    # K = 1 is refused by the public function; the construction itself is the identity for K = 1,
    # checked through two identical members (mean of equal outputs = the output)
    (m,) = _members(seed=2, k=1)
    merged = merge_discrete([m, m])
    x, u = random_states(np.random.default_rng(7), 16)
    np.testing.assert_allclose(merged.step(x, u), m.step(x, u), atol=AGREE)


def test_casadi_view_of_the_merged_model_matches_numpy():
    merged = merge_discrete(_members(seed=3, k=2))
    f = symbolic.step_function(merged)
    x, u = random_states(np.random.default_rng(8), 4)
    W, b = merged.last_layer
    for xi, ui in zip(x, u, strict=True):
        got = np.array(f(xi, ui, W, b)).ravel()
        np.testing.assert_allclose(got, merged.step(xi, ui), atol=1e-12)
    # and its Jacobian (what the MPC linearises) against central differences
    xs, us = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    jac = ca.Function("j", [xs, us], [ca.jacobian(f(xs, us, W, b), ca.vertcat(xs, us))])
    J = np.array(jac(x[0], u[0]))
    eps = 1e-6
    z0 = np.concatenate([x[0], u[0]])
    fd = np.stack([(merged.step(*np.split(z0 + eps * e, [13])) - merged.step(*np.split(z0 - eps * e, [13])))
                   / (2 * eps) for e in np.eye(17)], axis=1)
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_members_that_do_not_fit_are_refused_naming_the_field():
    a, b = _members(seed=4, k=2)
    with pytest.raises(ValueError, match="at least 2"):
        merge_discrete([a])
    with pytest.raises(ValueError, match=r"members\[1\]\.frame"):
        merge_discrete([a, dataclasses.replace(b, frame="heading")])
    with pytest.raises(ValueError, match=r"members\[1\]\.dt"):
        merge_discrete([a, dataclasses.replace(b, dt=0.05)])
    deeper = make_model(np.random.default_rng(9), hidden=(12, 8, 8, 8))
    with pytest.raises(ValueError, match="same depth"):
        merge_discrete([a, deeper])
    res = ResidualPhysicsMLP(a.weights, a.biases, a.input_mean, a.input_std, a.output_mean, a.output_std,
                             a.dt, vehicle="paper250")
    with pytest.raises(ValueError, match=r"members\[1\].*DiscreteTimeMLP"):
        merge_discrete([a, res])


def test_the_command_writes_the_merged_model_with_its_members(tmp_path, capsys):
    members = _members(seed=10, k=2)
    paths = []
    for i, m in enumerate(members):
        paths.append(save_model(m, tmp_path / f"m{i}.npz", provenance={"seed": i, "command": f"train {i}"}))
    out = tmp_path / "ens.npz"
    assert cli_main(["ensemble", *map(str, paths), "--out", str(out)]) == 0
    merged = load_model(out, kind="discrete")
    x, u = random_states(np.random.default_rng(11), 8)
    np.testing.assert_allclose(merged.step(x, u), merge_discrete(members).step(x, u), atol=AGREE)
    recs = read_header(out)["provenance"]["ensemble"]["members"]
    assert [r["seed"] for r in recs] == [0, 1]
    assert [r["arrays_sha256"] for r in recs] == [read_header(p)["arrays_sha256"] for p in paths]
    # one member: a one-line usage error, nothing written
    assert cli_main(["ensemble", str(paths[0]), "--out", str(tmp_path / "one.npz")]) == 2
    assert "at least 2" in capsys.readouterr().err
    assert not (tmp_path / "one.npz").exists()
