"""Offline training on synthetic nominal-model flights (seconds, one thread)."""

import numpy as np
import pytest
import torch

from almpc.learning import datasets
from almpc.learning.offline import NonFiniteLossError, TrainConfig, _rollout_loss, one_step_errors, train
from almpc.learning.synthetic import synthetic_flights
from almpc.models.factory import random_discrete_mlp
from almpc.models.torch_mlp import TorchDiscreteMLP
from almpc.systems import nominal
from almpc.systems.vehicles import PAPER_QUADROTOR

DT = 0.01


@pytest.fixture(scope="module")
def flights():
    return synthetic_flights(PAPER_QUADROTOR, np.random.default_rng(0), n_flights=6, duration=8.0, dt=DT)


@pytest.fixture(scope="module")
def split(flights):
    return datasets.split_flights(flights, val_fraction=0.34, rng=1)


def weights_of(model):
    return model.weights + model.biases


def test_training_reduces_validation_loss(split):
    """30 epochs of 13 batches (~1 s), the paper's network: validation loss falls by more than 10x
    (20.3x measured with torch 2.15)."""
    train_f, val_f = split
    result = train(train_f, val_f, TrainConfig(epochs=30, batch_size=256, patience=0), dt=DT,
                   vehicle="paper250")
    first, best = result.history[0]["val_loss"], result.metrics["best_val_loss"]
    assert best < first / 10.0, (first, best)
    errors = result.metrics["val_one_step"]
    # One-step errors well below the per-step change of the state (~0.02 m/s, ~0.1 rad/s at 10 ms).
    assert errors["v_rmse"] < 5e-3 and errors["w_rmse"] < 2e-2, errors
    assert result.model.hidden_sizes == (64, 32, 32) and result.model.residual
    assert result.metrics["epochs_run"] == 30 and not result.metrics["stopped_early"]


def test_continuous_baseline_trains(split):
    train_f, val_f = split
    config = TrainConfig(kind="continuous", epochs=30, batch_size=256, patience=0)
    result = train(train_f, val_f, config, dt=DT, vehicle="paper250")
    assert result.metrics["best_val_loss"] < result.history[0]["val_loss"] / 10.0
    assert type(result.model).__name__ == "ContinuousTimeMLP"
    assert result.metrics["val_one_step"]["v_rmse"] < 5e-3


def test_early_stopping_triggers(split):
    train_f, val_f = split
    # A 90% relative improvement per epoch is impossible for long: stops after `patience` epochs.
    config = TrainConfig(epochs=200, patience=3, min_delta=0.9, hidden_sizes=(16,))
    result = train(train_f, val_f, config, dt=DT, vehicle="paper250")
    assert result.metrics["stopped_early"]
    assert result.metrics["epochs_run"] == result.metrics["best_epoch"] + 3 < 200


def test_same_seed_same_weights(split):
    train_f, val_f = split
    config = TrainConfig(epochs=3, hidden_sizes=(16, 16), seed=7)
    a = train(train_f, val_f, config, dt=DT, vehicle="paper250").model
    b = train(train_f, val_f, config, dt=DT, vehicle="paper250").model
    for wa, wb in zip(weights_of(a), weights_of(b), strict=True):
        np.testing.assert_array_equal(wa, wb)
    c = train(train_f, val_f, TrainConfig(epochs=3, hidden_sizes=(16, 16), seed=8), dt=DT,
              vehicle="paper250").model
    assert not np.array_equal(a.weights[0], c.weights[0])


def test_resume_from_checkpoint_equals_uninterrupted_run(split, tmp_path):
    train_f, val_f = split
    full = train(train_f, val_f, TrainConfig(epochs=6, patience=0, hidden_sizes=(16,)), dt=DT,
                 vehicle="paper250").model
    ckpt = tmp_path / "m.npz.ckpt"
    # the checkpoint of a run stopped after epoch 3 (keep_checkpoint: as if interrupted there)
    first = train(train_f, val_f, TrainConfig(epochs=3, patience=0, hidden_sizes=(16,), checkpoint_every=3),
                  dt=DT, vehicle="paper250", checkpoint_path=ckpt, keep_checkpoint=True)
    assert ckpt.is_file() and len(first.data_sha256) == 64
    resumed = train(train_f, val_f, TrainConfig(epochs=6, patience=0, hidden_sizes=(16,)), dt=DT,
                    vehicle="paper250", checkpoint_path=ckpt, resume=True)
    assert resumed.metrics["epochs_run"] == 6 and len(resumed.history) == 6
    assert resumed.data_sha256 == first.data_sha256
    for wa, wb in zip(weights_of(full), weights_of(resumed.model), strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert not ckpt.exists(), "a finished run removes its checkpoint"


def test_resume_refuses_a_checkpoint_of_other_data_vehicle_or_settings(split, tmp_path):
    train_f, val_f = split
    ckpt = tmp_path / "m.npz.ckpt"
    config = TrainConfig(epochs=2, patience=0, hidden_sizes=(8,), checkpoint_every=1)
    train(train_f, val_f, config, dt=DT, vehicle="paper250", checkpoint_path=ckpt, keep_checkpoint=True)
    before = ckpt.read_bytes()
    cases = [
        (dict(train_flights=train_f[1:]), r"data_sha256: checkpoint '[0-9a-f]{12}\.\.\.', this run"),
        (dict(vehicle="crazyflie"), r"vehicle: checkpoint 'paper250', this run 'crazyflie'"),
        (dict(config=TrainConfig(epochs=4, hidden_sizes=(16,))),
         r"config\.hidden_sizes: checkpoint \[8\], this run \[16\]"),
        (dict(config=TrainConfig(epochs=4, hidden_sizes=(8,), learning_rate=1e-2)), r"config\.learning_rate"),
        (dict(input_kind="pwm"), r"input_kind: checkpoint 'thrust', this run 'pwm'"),
    ]
    for change, message in cases:
        kwargs = dict(train_flights=train_f, val_flights=val_f,
                      config=TrainConfig(epochs=4, hidden_sizes=(8,)),
                      dt=DT, vehicle="paper250", checkpoint_path=ckpt, resume=True) | change
        with pytest.raises(ValueError, match=message) as info:
            train(**kwargs)
        assert "belongs to another run" in str(info.value) and "\n" not in str(info.value)
        assert ckpt.read_bytes() == before, "a refused resume leaves the checkpoint as it was"
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(train_f, val_f, config, dt=DT, vehicle="paper250", checkpoint_path=tmp_path / "none.ckpt",
              resume=True)


def test_a_non_finite_loss_stops_training_naming_the_epoch(split, tmp_path):
    train_f, val_f = split
    ckpt = tmp_path / "m.npz.ckpt"
    # Adam with a step of 1e20 blows the weights up within the first epoch
    with pytest.raises(NonFiniteLossError, match=r"loss (inf|nan) at epoch 1 \(batch \d+ of \d+\); stopped, "
                                                  r"no model written"):
        train(train_f, val_f, TrainConfig(epochs=5, hidden_sizes=(8,), learning_rate=1e20, batch_size=64),
              dt=DT, vehicle="paper250", checkpoint_path=ckpt)


def test_rollout_loss_trains_and_matches_numpy_rollout(split):
    train_f, val_f = split
    result = train(train_f, val_f, TrainConfig(epochs=4, rollout_steps=5, hidden_sizes=(16, 16)), dt=DT,
                   vehicle="paper250")
    assert np.isfinite(result.metrics["best_val_loss"])
    # The torch rollout loss against an independent numpy computation of the same quantity.
    model = random_discrete_mlp(np.random.default_rng(3), (16, 16), dt=DT, last_scale=0.1)
    X, U = datasets.transition_windows(val_f, DT, 5)
    X, U = X[:200], U[:200]
    scale = np.full(10, 0.3)
    net = TorchDiscreteMLP.from_numpy_model(model)
    with torch.no_grad():
        got = float(_rollout_loss(net, torch.as_tensor(X), torch.as_tensor(U), torch.as_tensor(scale)))
    pred = model.rollout(X[:, 0], U)[:, 1:]
    q_true = datasets.align_quaternion_sign(X[:, 1:, 6:10], pred[..., 6:10])
    err = np.concatenate([pred[..., 3:6] - X[:, 1:, 3:6], pred[..., 6:10] - q_true,
                          pred[..., 10:13] - X[:, 1:, 10:13]], axis=-1) / scale
    np.testing.assert_allclose(got, np.mean(err**2), rtol=1e-10)


def test_a_strided_rollout_loss_trains_on_every_nth_window(split):
    from almpc.learning.offline import _discrete_arrays

    train_f, _ = split
    config = TrainConfig(rollout_steps=5, window_stride=3)
    z_all, _, X_all, _ = _discrete_arrays(train_f, DT, TrainConfig(rollout_steps=5))
    z, _, X, _ = _discrete_arrays(train_f, DT, config)
    np.testing.assert_array_equal(X, X_all[::3])
    np.testing.assert_array_equal(z, z_all[::3])
    with pytest.raises(ValueError, match="window_stride: expected 1 unless the kind is lstm, history_mlp"):
        TrainConfig(window_stride=3)  # a one-step discrete model has no windows to thin


def test_config_validation():
    with pytest.raises(ValueError, match="kind"):
        TrainConfig(kind="hybrid")
    with pytest.raises(ValueError, match="rollout_steps"):
        TrainConfig(kind="continuous", rollout_steps=5)
    with pytest.raises(ValueError, match="output_weights"):
        TrainConfig(output_weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)


def test_nominal_model_has_near_zero_one_step_error_on_synthetic_data(flights):
    """The data really are the nominal model (a check of the generator and of one_step_errors)."""

    class Nominal:
        def step(self, x, u):
            x_next = x
            for _ in range(2):
                x_next = nominal.rk4_step(x_next, u, DT / 2, PAPER_QUADROTOR)
            x_next[:, 6:10] /= np.linalg.norm(x_next[:, 6:10], axis=1, keepdims=True)
            return x_next

    errors = one_step_errors(Nominal(), flights, DT)
    assert errors["v_rmse"] < 1e-12 and errors["w_rmse"] < 1e-12 and errors["attitude_rmse_deg"] < 1e-10


def test_heading_frame_model_trains_and_is_yaw_invariant(split):
    """``frame="heading"``: the training inputs lose the quaternion's z (floored std), the loss falls
    like the world model's, and the one-step errors of flights rotated about world z are the same."""
    import dataclasses

    from almpc.models.heading import rotate_states

    train_f, val_f = split
    result = train(train_f, val_f, TrainConfig(epochs=15, batch_size=256, patience=0, frame="heading",
                                               rollout_steps=3), dt=DT, vehicle="paper250")
    model = result.model
    assert model.frame == "heading"
    assert model.input_std[6] == pytest.approx(datasets.INPUT_STD_FLOOR, rel=1e-6)  # tilt q_z is 0 (float32)
    assert result.metrics["best_val_loss"] < result.history[0]["val_loss"] / 5.0
    cs = np.array([np.cos(0.7), np.sin(0.7)])  # 80 deg of yaw
    rotated = [dataclasses.replace(f, x=rotate_states(f.x, cs)) for f in val_f]
    same, turned = one_step_errors(model, val_f, DT), one_step_errors(model, rotated, DT)
    for key in ("v_rmse", "w_rmse"):
        assert abs(same[key] - turned[key]) < 1e-9 * same[key], (key, same[key], turned[key])
    with pytest.raises(ValueError, match="frame"):
        TrainConfig(kind="continuous", frame="heading")


def test_training_data_left_out_is_counted(split):
    """A flight too short for any window contributes nothing, and the metrics say so."""
    train_f, val_f = split
    short = train_f[0].slice(0, 4)
    short.meta["name"] = "too_short"
    result = train([*train_f, short], val_f, TrainConfig(epochs=1, hidden_sizes=(8,), rollout_steps=5), dt=DT,
                   vehicle="paper250")
    unused = result.metrics["unused_train_data"]
    assert unused["flights_without_window"] == ["too_short"] and unused["rows_outside_windows"] == 4
    X, _ = datasets.transition_windows(train_f, DT, 5)
    assert result.metrics["train_samples"] == X.shape[0]  # the short flight added no sample
