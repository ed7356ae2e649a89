"""Training of the baselines of the field (kinds "residual_physics" and "lstm") on small synthetic data."""

import dataclasses

import numpy as np
import pytest

from almpc.learning.offline import TrainConfig, _config_signature, history_windows, train
from almpc.learning.synthetic import synthetic_flights
from almpc.models.lstm import LSTMDynamics
from almpc.models.residual_physics import ResidualPhysicsMLP
from almpc.systems.vehicles import PAPER_QUADROTOR


@pytest.fixture(scope="module")
def flights():
    # drag and a thrust gain the nominal model lacks: a residual to learn
    vehicle = dataclasses.replace(PAPER_QUADROTOR, mass=PAPER_QUADROTOR.mass * 1.1)
    fl = synthetic_flights(vehicle, np.random.default_rng(0), n_flights=3, duration=2.0, dt=0.01)
    return fl[:2], fl[2:]


def test_residual_physics_training_decreases_the_loss(flights):
    train_f, val_f = flights
    config = TrainConfig(kind="residual_physics", hidden_sizes=(16,), epochs=8, batch_size=64, patience=0,
                         learning_rate=3e-3)
    result = train(train_f, val_f, config, dt=0.01, vehicle="paper250")
    assert isinstance(result.model, ResidualPhysicsMLP)
    losses = [h["train_loss"] for h in result.history]
    assert losses[-1] < 0.5 * losses[0]
    # it beats the physics model it corrects (a 10 % mass error) on held-out transitions
    from almpc.learning.datasets import transition_windows

    X, U = transition_windows(val_f, 0.01, 1)
    err_model = np.abs(result.model.step(X[:, 0], U[:, 0])[:, 3:6] - X[:, 1, 3:6]).mean()
    err_phys = np.abs(result.model.physics_step(X[:, 0], U[:, 0])[:, 3:6] - X[:, 1, 3:6]).mean()
    assert err_model < 0.5 * err_phys
    again = train(train_f, val_f, config, dt=0.01, vehicle="paper250")  # deterministic
    for a, b in zip(result.model.weights, again.model.weights, strict=True):
        np.testing.assert_array_equal(a, b)


def test_lstm_training_decreases_the_rollout_loss(flights):
    train_f, val_f = flights
    config = TrainConfig(kind="lstm", hidden_sizes=(16,), history=4, rollout_steps=6, epochs=6, batch_size=64,
                         patience=0, learning_rate=3e-3, window_stride=2)
    result = train(train_f, val_f, config, dt=0.01, vehicle="paper250")
    assert isinstance(result.model, LSTMDynamics) and result.model.history == 4
    losses = [h["train_loss"] for h in result.history]
    assert losses[-1] < 0.85 * losses[0]
    X, U = history_windows(train_f, 0.01, config)
    assert X.shape[1:] == (11, 13) and U.shape[1:] == (10, 4)
    assert result.metrics["train_samples"] == X.shape[0]
    assert set(result.metrics["val_one_step"]) == {"v_rmse", "w_rmse", "attitude_rmse_deg", "samples"}


@pytest.mark.parametrize("fields, message", [
    ({"kind": "lstm", "rollout_steps": 0}, "horizon of its rollout loss"),
    ({"kind": "lstm", "rollout_steps": 5, "hidden_sizes": (8, 8)}, "one width"),
    ({"kind": "residual_physics", "rollout_steps": 5}, "residual physics"),
    ({"kind": "residual_physics", "frame": "heading"}, "frame"),
    ({"kind": "lstm", "rollout_steps": 5, "hidden_sizes": (8,), "history": 0}, "history"),
])
def test_config_refuses(fields, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**fields)


def test_existing_kinds_checkpoint_signature_unchanged():
    """The new fields stay out of the other kinds' checkpoint signature (old checkpoints still resume)."""
    assert "history" not in _config_signature(TrainConfig())
    assert _config_signature(TrainConfig(kind="lstm", rollout_steps=5, hidden_sizes=(8,)))["history"] == 10
