"""Training arrays: windows, targets, quaternion signs, acceleration labels, splits."""

import numpy as np
import pytest

from almpc.data.flightlog import FlightLog
from almpc.learning import datasets
from almpc.learning.synthetic import synthetic_flights
from almpc.models.factory import random_discrete_mlp
from almpc.models.mlp import network_input
from almpc.systems.vehicles import PAPER_QUADROTOR


def flight(T=50, dt=0.01, name="f", rng=None):
    rng = np.random.default_rng(0) if rng is None else rng
    q = rng.normal(size=(T, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = np.concatenate([rng.normal(size=(T, 6)), q, rng.normal(size=(T, 3))], axis=1)
    return FlightLog(np.arange(T) * dt, x, rng.uniform(0.3, 0.9, (T, 4)), meta={"name": name})


def test_windows_shapes_and_subsampling():
    f = flight(T=50)
    X, U = datasets.transition_windows([f], 0.01, 3)
    assert X.shape == (47, 4, 13) and U.shape == (47, 3, 4)
    np.testing.assert_array_equal(X[5, 2], f.x[7])
    np.testing.assert_array_equal(U[5, 2], f.u[7])
    X2, U2 = datasets.transition_windows([f], 0.02, 1)  # stride 2, both phases: 24 + 24 windows
    assert X2.shape == (48, 2, 13)
    np.testing.assert_array_equal(X2[0], f.x[[0, 2]])
    with pytest.raises(ValueError, match="integer multiple"):
        datasets.transition_windows([f], 0.015, 1)


def test_windows_do_not_cross_time_gaps():
    f = flight(T=40)
    t = f.t.copy()
    t[20:] += 1.0  # a one-second gap between samples 19 and 20
    gapped = FlightLog(t, f.x, f.u, meta={"name": "gap"})
    X, _ = datasets.transition_windows([gapped], 0.01, 1)
    assert X.shape[0] == 19 + 19
    assert not any(np.array_equal(w[0], f.x[19]) and np.array_equal(w[1], f.x[20]) for w in X)


@pytest.mark.parametrize("residual", [True, False])
def test_targets_invert_the_model_output_map(residual):
    """A model whose network emits exactly the target reproduces x_next (up to q normalisation)."""
    f = flight(T=30)
    X, U = datasets.transition_windows([f], 0.01, 1)
    o = datasets.discrete_targets(X[:, 0], X[:, 1], residual)
    model = random_discrete_mlp(np.random.default_rng(1), (8,), residual=residual)
    # phi = 1, W_last = 0, bias chosen so that the de-normalised output is o for one sample.
    for i in range(5):
        b = (o[i] - model.output_mean) / model.output_std
        pred = model.output_from_features(X[i, 0], np.ones(8), np.zeros((10, 8)), b)
        np.testing.assert_allclose(pred[3:6], X[i, 1, 3:6], atol=1e-12)
        np.testing.assert_allclose(pred[10:13], X[i, 1, 10:13], atol=1e-12)
        q_true = X[i, 1, 6:10]
        assert abs(abs(pred[6:10] @ q_true) - 1.0) < 1e-12  # same attitude


def test_target_quaternion_sign_is_continuous_with_canonical_input():
    x_now = np.zeros((2, 13))
    x_now[:, 6:10] = [[-0.9, 0.1, 0.3, np.sqrt(1 - 0.91)], [0.9, 0.1, 0.3, np.sqrt(1 - 0.91)]]
    x_next = x_now.copy()
    x_next[0, 6:10] *= -1  # same attitude, other sign
    o = datasets.next_state_outputs(x_now, x_next)
    assert np.all(o[:, 3] > 0)
    residual = datasets.discrete_targets(x_now, x_next, residual=True)
    np.testing.assert_allclose(residual[:, 3:7], 0.0, atol=1e-15)


def test_acceleration_labels_of_a_smooth_signal():
    """v = A sin(2 pi f t), f far below the cutoff: labels = derivative to 1% (away from the ends)."""
    t = np.arange(0, 4, 0.01)
    x = np.zeros((t.size, 13))
    x[:, 6] = 1.0
    x[:, 3] = 0.7 * np.sin(2 * np.pi * 1.0 * t)
    x[:, 12] = 2.0 * np.cos(2 * np.pi * 0.5 * t)
    f = FlightLog(t, x, np.full((t.size, 4), 0.6))
    acc = datasets.acceleration_labels(f, cutoff_hz=15.0)
    inner = slice(20, -20)
    np.testing.assert_allclose(acc[inner, 0], 0.7 * 2 * np.pi * np.cos(2 * np.pi * t[inner]), atol=0.01 * 4.4)
    np.testing.assert_allclose(acc[inner, 5], -2.0 * np.pi * np.sin(np.pi * t[inner]), atol=0.01 * 6.3)
    np.testing.assert_allclose(acc[:, 1:5], 0.0, atol=1e-12)


def test_filtering_reduces_label_noise():
    rng = np.random.default_rng(2)
    flights = synthetic_flights(PAPER_QUADROTOR, rng, n_flights=1, duration=5.0, state_noise_std=0.01)
    clean = synthetic_flights(PAPER_QUADROTOR, np.random.default_rng(2), n_flights=1, duration=5.0)
    truth = datasets.acceleration_labels(clean[0], cutoff_hz=1e9)
    raw = datasets.acceleration_labels(flights[0], cutoff_hz=1e9)  # no filter
    filtered = datasets.acceleration_labels(flights[0], cutoff_hz=10.0)
    assert np.sqrt(np.mean((filtered - truth) ** 2)) < 0.3 * np.sqrt(np.mean((raw - truth) ** 2))


def test_split_by_whole_flights():
    flights = [flight(T=10, name=f"f{i}", rng=np.random.default_rng(i)) for i in range(10)]
    train, val = datasets.split_flights(flights, val_fraction=0.2, rng=0)
    assert len(val) == 2 and len(train) == 8
    assert {f.name for f in train}.isdisjoint({f.name for f in val})
    train2, val2 = datasets.split_flights(flights, val_fraction=0.2, rng=0)
    assert [f.name for f in val2] == [f.name for f in val]
    train, val = datasets.split_flights(flights, val_filter="f3")
    assert [f.name for f in val] == ["f3"]
    with pytest.raises(ValueError, match="val_filter"):
        datasets.split_flights(flights, val_filter="nothing")
    with pytest.raises(ValueError, match="val_fraction"):
        datasets.split_flights(flights[:1], val_fraction=0.2)
    assert datasets.split_flights(flights, val_fraction=0.0)[1] == []


def test_normalization_floors_constant_columns():
    z = np.ones((10, 14))
    stats = datasets.normalization(z, np.zeros((10, 10)))
    assert np.all(stats.input_std == datasets.INPUT_STD_FLOOR)
    assert np.all(stats.output_std == datasets.OUTPUT_STD_FLOOR)


# --- regression: the training arrays of the shipped models (before windowing moved to preprocess) ---
def _reference_windows(flights, dt, steps, tol=0.25):
    """The former ``transition_windows`` (own gap scan and phase loop), kept as the reference."""
    xs, us = [], []
    for f in flights:
        step = np.diff(f.t)
        breaks = np.flatnonzero(np.abs(step - f.dt) > tol * f.dt) + 1
        edges = np.concatenate([[0], breaks, [f.t.size]])
        stride = int(round(dt / f.dt))
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            if b - a < 2:
                continue
            for phase in range(stride):
                x, u = f.x[a + phase:b:stride], f.u[a + phase:b:stride]
                n = x.shape[0] - steps
                if n >= 1:
                    idx = np.arange(n)[:, None] + np.arange(steps + 1)[None, :]
                    xs.append(x[idx])
                    us.append(u[idx[:, :steps]])
    return np.concatenate(xs), np.concatenate(us)


def _gapped_flights():
    """Runs [0, 30), [30, 60), [61, 100), [100, 120) and [0, 20), [20, 60): every kind of break."""
    a = flight(T=120, name="a", rng=np.random.default_rng(3))
    t = a.t.copy()
    t[30:] += 0.5      # a long gap
    t[60:] += 0.01     # 59 -> 60 and 60 -> 61 are 2 dt: sample 60 stands alone
    t[61:] += 0.01
    t[80:] += 0.002    # 1.2 dt: timestamp jitter inside GAP_TOL, no break
    t[100:] += 0.003   # 1.3 dt: a break
    b = flight(T=60, name="b", rng=np.random.default_rng(4))
    tb = b.t.copy()
    tb[20:] -= 0.01    # a duplicate time stamp (zero step): a break
    return [FlightLog(t, a.x, a.u, meta={"name": "a"}), FlightLog(tb, b.x, b.u, meta={"name": "b"})]


@pytest.mark.parametrize(("dt", "steps", "count"), [(0.01, 1, 29 + 29 + 38 + 19 + 19 + 39),
                                                    (0.01, 5, 25 + 25 + 34 + 15 + 15 + 35),
                                                    (0.05, 3, 15 + 15 + 24 + 5 + 5 + 25)])
def test_windows_on_gapped_flights_match_the_former_implementation(dt, steps, count):
    flights = _gapped_flights()
    X, U = datasets.transition_windows(flights, dt, steps)
    X_ref, U_ref = _reference_windows(flights, dt, steps)
    assert X.shape == (count, steps + 1, 13) and U.shape == (count, steps, 4)
    np.testing.assert_array_equal(X, X_ref)  # bit-identical, in the same order
    np.testing.assert_array_equal(U, U_ref)
    if dt == 0.05:  # phase 0 of run [0, 30) has 3 windows (starts 0, 5, 10); then phase 1: rows 1, 6, 11, 16
        np.testing.assert_array_equal(X[3], flights[0].x[[1, 6, 11, 16]])
        np.testing.assert_array_equal(U[3], flights[0].u[[1, 6, 11]])


def test_acceleration_samples_use_the_same_runs():
    flights = _gapped_flights()
    z, acc = datasets.acceleration_samples(flights, cutoff_hz=10.0)
    assert z.shape == (30 + 30 + 39 + 20 + 20 + 40, 14) and acc.shape == (z.shape[0], 6)
    np.testing.assert_array_equal(z[30:60], network_input(flights[0].x[30:60], flights[0].u[30:60]))


def test_normalization_is_the_floored_population_std_bit_for_bit():
    rng = np.random.default_rng(5)
    z = np.column_stack([rng.normal(2.0, 3.0, (200, 13)), np.full(200, 0.5)])
    o = rng.normal(0.0, 1e-3, (200, 10))
    stats = datasets.normalization(z, o)
    np.testing.assert_array_equal(stats.input_mean, z.mean(0))
    np.testing.assert_array_equal(stats.input_std, np.maximum(z.std(0), datasets.INPUT_STD_FLOOR))
    np.testing.assert_array_equal(stats.output_std, np.maximum(o.std(0), datasets.OUTPUT_STD_FLOOR))
    assert stats.input_std[13] == datasets.INPUT_STD_FLOOR and stats.input_std.flags.writeable
    z[3, 2] = np.nan
    with pytest.raises(ValueError, match="network inputs: expected finite"):
        datasets.normalization(z, o)
