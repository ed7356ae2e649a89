"""The history MLP (almpc.models.history_mlp): the numpy step against a written-out formula, the
register's shift along a rollout, the torch twin (1e-10), the evaluation's window hook, model files,
training on synthetic flights, and the MPC's refusal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from almpc.learning.offline import TrainConfig, history_windows, train
from almpc.learning.synthetic import synthetic_flights
from almpc.models.files import check_model_fits, load_model, read_header, save_model
from almpc.models.history_mlp import HistoryMLP, history_width
from almpc.models.mlp import NY, elu, network_input
from almpc.models.torch_mlp import TorchHistoryMLP
from almpc.systems.vehicles import PAPER_QUADROTOR

from .test_mlp_reference import random_states


def make_history_model(rng, k=3, hidden=(12, 8)) -> HistoryMLP:
    sizes = (history_width(k), *hidden, NY)
    weights = [rng.normal(size=(o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    biases = [0.1 * rng.normal(size=o) for o in sizes[1:]]
    return HistoryMLP(weights, biases, input_mean=0.1 * rng.normal(size=sizes[0]),
                      input_std=rng.uniform(0.5, 2.0, sizes[0]), output_mean=0.01 * rng.normal(size=NY),
                      output_std=rng.uniform(0.01, 0.1, NY), dt=0.01, history=k, vehicle="paper250")


def _windows(rng, n=6, L=4, T=5):
    X_hist = np.stack([random_states(rng, L)[0] for _ in range(n)])
    U_hist = rng.uniform(0, 1, (n, L, 4))
    x0, _ = random_states(rng, n)
    return X_hist, U_hist, x0, rng.uniform(0, 1, (n, T, 4))


def test_step_is_the_written_out_formula():
    rng = np.random.default_rng(0)
    m = make_history_model(rng, k=2)
    x, u = random_states(rng, 5)
    Wh, Uh = rng.normal(size=(5, 2, 3)), rng.uniform(0, 1, (5, 2, 4))
    z = np.concatenate([network_input(x, u), Wh[:, 0], Uh[:, 0], Wh[:, 1], Uh[:, 1]], axis=1)  # newest first
    h = (z - m.input_mean) / m.input_std
    h = elu(h @ m.weights[0].T + m.biases[0])
    h = elu(h @ m.weights[1].T + m.biases[1])
    o = (h @ m.weights[2].T + m.biases[2]) * m.output_std + m.output_mean
    q = np.where(x[:, 6:7] < 0, -x[:, 6:10], x[:, 6:10]) + o[:, 3:7]
    expect = np.concatenate([x[:, 0:3] + 0.01 * x[:, 3:6], x[:, 3:6] + o[:, 0:3],
                             q / np.linalg.norm(q, axis=1, keepdims=True), x[:, 10:13] + o[:, 7:10]], axis=1)
    np.testing.assert_allclose(m.step(x, u, Wh, Uh), expect, atol=1e-12)


def test_rollout_shifts_the_predicted_rate_and_the_logged_input_into_the_register():
    rng = np.random.default_rng(1)
    m = make_history_model(rng, k=3)
    X_hist, U_hist, x0, U = _windows(rng)
    pred = m.predict(X_hist, U_hist, x0, U)
    # step by step with an explicit list: the register is the last 3 (w, u), newest first
    ws = list(X_hist[:, :, 10:13].transpose(1, 0, 2)) + [x0[:, 10:13]]
    us = list(U_hist.transpose(1, 0, 2))
    x = x0
    for j in range(U.shape[1]):
        Wh = np.stack(ws[-2:-5:-1], axis=1)   # w_{t-1}, w_{t-2}, w_{t-3}
        Uh = np.stack(us[-1:-4:-1], axis=1)   # u_{t-1}, u_{t-2}, u_{t-3}
        x = m.step(x, U[:, j], Wh, Uh)
        np.testing.assert_allclose(pred[:, j + 1], x, atol=1e-12)
        ws.append(x[:, 10:13])
        us.append(U[:, j])
    with pytest.raises(ValueError, match="history = 3"):
        m.predict(X_hist[:, :2], U_hist[:, :2], x0, U)


def test_torch_twin_matches_numpy():
    rng = np.random.default_rng(2)
    m = make_history_model(rng, k=3)
    net = TorchHistoryMLP.from_numpy_model(m)
    X_hist, U_hist, x0, U = _windows(rng)
    got = net(*(torch.as_tensor(a) for a in (X_hist, U_hist, x0, U))).detach().numpy()
    np.testing.assert_allclose(got, m.predict(X_hist, U_hist, x0, U), atol=1e-10)
    back = net.to_numpy_model()
    for a, b in zip(back.weights, m.weights, strict=True):
        np.testing.assert_array_equal(a, b)


def test_rollout_windows_reads_the_log_before_each_start():
    rng = np.random.default_rng(3)
    m = make_history_model(rng, k=2)
    x, _ = random_states(rng, 40)
    u = rng.uniform(0, 1, (40, 4))
    starts = np.array([0, 5, 20])
    pred = m.rollout_windows(x, u, starts, 4)
    for i, s in enumerate(starts):
        back = np.maximum(np.arange(s - 2, s), 0)
        one = m.predict(x[back][None], u[back][None], x[s][None], u[s:s + 4][None])
        np.testing.assert_allclose(pred[i], one[0], atol=1e-12)


def test_model_file_round_trip_and_the_mpc_refuses_it(tmp_path):
    m = make_history_model(np.random.default_rng(4), k=4)
    path = save_model(m, tmp_path / "h.npz", provenance={"seed": 0})
    back = load_model(path, kind="history_mlp")
    assert isinstance(back, HistoryMLP) and back.history == 4
    arch = read_header(path)["architecture"]
    assert arch["history"] == 4 and arch["n_in"] == 14 + 7 * 4
    x, u = random_states(np.random.default_rng(5), 3)
    Wh, Uh = np.zeros((3, 4, 3)), np.zeros((3, 4, 4))
    np.testing.assert_array_equal(back.step(x, u, Wh, Uh), m.step(x, u, Wh, Uh))
    with pytest.raises(ValueError, match="kind"):
        check_model_fits(back, "paper250", control_dt=0.01)


def test_training_learns_the_one_step_residual():
    vehicle = dataclasses.replace(PAPER_QUADROTOR, mass=PAPER_QUADROTOR.mass * 1.1)
    flights = synthetic_flights(vehicle, np.random.default_rng(0), n_flights=3, duration=2.0, dt=0.01)
    config = TrainConfig(kind="history_mlp", hidden_sizes=(16, 16), history=3, epochs=8, batch_size=64,
                         patience=0, learning_rate=3e-3)
    result = train(flights[:2], flights[2:], config, dt=0.01, vehicle="paper250")
    assert isinstance(result.model, HistoryMLP) and result.model.history == 3
    losses = [h["train_loss"] for h in result.history]
    assert losses[-1] < 0.5 * losses[0]
    X, U = history_windows(flights[:2], 0.01, config)
    assert X.shape[1:] == (5, 13) and U.shape[1:] == (4, 4)  # 3 history steps, one predicted
    # the past rates and inputs take the stats of the current ones
    np.testing.assert_array_equal(result.model.input_std[14:21], result.model.input_std[7:14])
    with pytest.raises(ValueError, match="'mse' for the history models"):
        TrainConfig(kind="history_mlp", loss="cauchy")
