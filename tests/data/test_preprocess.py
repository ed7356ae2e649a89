"""Preprocessing against analytic references: filter gains, exact resampling, splits, pairs, stats."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.data.flightlog import FlightLog, read_dataset, write_dataset
from almpc.data.preprocess import (
    NormalizationStats,
    butterworth_lowpass,
    filter_flight,
    regular_runs,
    resample_flight,
    slerp,
    split_flights,
    split_segments,
    subsample_stride,
    transitions,
    window_rows,
    windows,
)
from almpc.geometry import quaternion as qt

FS = 100.0


def _sine_amplitude(y, f, t):
    A = np.column_stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)])
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(np.hypot(*c))


@pytest.mark.parametrize("f", [1.0, 5.0, 10.0])
def test_butterworth_gain_matches_analytic(f):
    t = np.arange(4000) / FS
    x = np.sin(2 * np.pi * f * t)
    mid = slice(1000, 3000)  # away from the edges
    # |H| of the digital (bilinear, pre-warped) 4th-order Butterworth with a 5 Hz cutoff
    gain = 1.0 / np.sqrt(1.0 + (np.tan(np.pi * f / FS) / np.tan(np.pi * 5.0 / FS)) ** 8)
    y = butterworth_lowpass(x, 5.0, FS)
    assert _sine_amplitude(y[mid], f, t[mid]) == pytest.approx(gain**2, rel=2e-3)   # forward-backward
    y1 = butterworth_lowpass(x, 5.0, FS, zero_phase=False)
    assert _sine_amplitude(y1[mid], f, t[mid]) == pytest.approx(gain, rel=2e-3)


def test_butterworth_validation_and_short_signal():
    with pytest.raises(ValueError, match="cutoff_hz"):
        butterworth_lowpass(np.zeros(10), 60.0, FS)
    np.testing.assert_allclose(butterworth_lowpass(np.full((5, 2), 3.0), 5.0, FS), 3.0, atol=1e-12)


def _rotation_flight(n=300, dt=0.01, w=(0.3, -0.2, 1.0), segments=None):
    t = np.arange(n) * dt
    w = np.asarray(w)
    q = qt.exp_map(t[:, None] * w[None, :])          # constant body rate about a fixed axis: exact
    x = np.zeros((n, 13))
    x[:, 0:3] = np.column_stack([t, 2 * t, -t])
    x[:, 3:6] = [1.0, 2.0, -1.0]
    x[:, 6:10] = q
    x[:, 10:13] = w
    u = np.repeat(np.arange(n)[:, None], 4, axis=1).astype(float)
    meta = {"name": "rot", "flight": "rot"}
    if segments:
        meta["segments"] = segments
    return FlightLog(t, x, u, "pwm", "crazyflie", meta, {"vbat": 4.0 - 0.001 * np.arange(n)})


def test_resample_is_exact_for_linear_motion_and_constant_rate():
    f = _rotation_flight()
    r = resample_flight(f, 0.025)
    tn = np.arange(0, 2.99 + 1e-9, 0.025)
    np.testing.assert_allclose(r.t, tn, atol=1e-12)
    np.testing.assert_allclose(r.x[:, 0:3], np.column_stack([tn, 2 * tn, -tn]), atol=1e-12)
    np.testing.assert_allclose(r.x[:, 6:10], qt.exp_map(tn[:, None] * np.array([0.3, -0.2, 1.0])), atol=1e-12)
    np.testing.assert_allclose(r.u[:, 0], np.floor(tn / 0.01 + 1e-9), atol=0)       # zero-order hold
    np.testing.assert_allclose(r.extras["vbat"], 4.0 - 0.1 * tn, atol=1e-12)
    lin = resample_flight(f, 0.025, inputs="linear")
    np.testing.assert_allclose(lin.u[:, 0], tn / 0.01, atol=1e-9)


def test_slerp_midpoint():
    q0 = qt.identity()
    q1 = qt.exp_map(np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(slerp(q0, q1, 0.5), qt.exp_map(np.array([0.0, 0.0, 0.5])), atol=1e-14)


def test_resample_and_filter_respect_segments():
    f = _rotation_flight(segments=[[0, 100], [150, 300]])
    r = resample_flight(f, 0.02)
    assert r.meta["segments"] == [[0, 50], [50, 125]]
    assert r.t[49] == pytest.approx(0.98) and r.t[50] == pytest.approx(1.5)
    g = filter_flight(f, 5.0, 5.0)
    np.testing.assert_allclose(np.linalg.norm(g.x[:, 6:10], axis=1), 1.0, atol=1e-12)
    # a filtered linear ramp stays a ramp away from the edges; segments are filtered on their own
    np.testing.assert_allclose(g.u[20:80, 0], f.u[20:80, 0], atol=0.05)
    assert len(split_segments(g)) == 2


def test_filter_reduces_attitude_noise():
    rng = np.random.default_rng(0)
    f = _rotation_flight(n=1000)
    noisy = f.x.copy()
    noisy[:, 6:10] = qt.boxplus(f.x[:, 6:10], 0.01 * rng.normal(size=(1000, 3)))
    g = filter_flight(FlightLog(f.t, noisy, f.u, "pwm", "crazyflie", dict(f.meta)), 5.0, None)
    err_before = qt.angle_between(noisy[100:900, 6:10], f.x[100:900, 6:10]).mean()
    err_after = qt.angle_between(g.x[100:900, 6:10], f.x[100:900, 6:10]).mean()
    assert err_after < 0.4 * err_before


def _named(name, n=20, family="a"):
    t = np.arange(n) * 0.01
    x = np.zeros((n, 13))
    x[:, 6] = 1.0
    x[:, 0] = np.arange(n)
    meta = {"name": name, "flight": name, "family": family}
    return FlightLog(t, x, np.zeros((n, 4)), "pwm", "crazyflie", meta)


def test_split_by_whole_flights():
    flights = [_named(f"f{i}") for i in range(10)]
    seg = split_segments(_rotation_flight(segments=[[0, 100], [150, 300]]))   # two pieces of flight "rot"
    train, test = split_flights(flights + seg, (0.7, 0.3), seed=1)
    names = lambda fs: {f.meta["flight"] for f in fs}
    assert names(train).isdisjoint(names(test)) and len(names(train)) + len(names(test)) == 11
    assert ("rot" in names(train)) == (len([f for f in train if f.meta["flight"] == "rot"]) == 2)
    again = split_flights(flights + seg, (0.7, 0.3), seed=1)
    assert [f.name for f in again[0]] == [f.name for f in train]
    other = split_flights(flights + seg, (0.7, 0.3), seed=2)
    assert [f.name for f in other[0]] != [f.name for f in train]
    held = [_named("c1", family="circle"), _named("c2", family="circle"), _named("l1", family="line")]
    rest, out = split_flights(held, predicate=lambda f: f.meta["family"] == "circle")
    assert [f.name for f in out] == ["c1", "c2"] and [f.name for f in rest] == ["l1"]
    with pytest.raises(ValueError, match="fractions"):
        split_flights(flights, (0.5, 0.6))


def test_transitions_and_windows_never_cross_boundaries():
    f = _rotation_flight(n=100, segments=[[0, 40], [40, 100]])
    t = f.t.copy()
    t[70:] += 0.05   # an irregular step inside the second segment
    f = FlightLog(t, f.x, f.u, "pwm", "crazyflie", f.meta)
    X, U, Xn = transitions([f], 0.01)
    assert X.shape == (39 + 29 + 29, 13)   # segment 0: 39 pairs; segment 1 split by the gap: 29 + 29
    np.testing.assert_allclose(Xn[:, 0] - X[:, 0], 0.01, atol=1e-12)           # px = t: consecutive only
    X0, Us, Xs = windows([f], 10, dt=0.01)
    assert X0.shape == (30 + 20 + 20, 13) and Us.shape == (70, 10, 4) and Xs.shape == (70, 11, 13)
    np.testing.assert_array_equal(Xs[:, 0], X0)
    np.testing.assert_allclose(np.diff(Xs[:, :, 0], axis=1), 0.01, atol=1e-12)
    np.testing.assert_allclose(Us[:, 1:, 0] - Us[:, :-1, 0], 1.0)


def test_normalization_stats():
    rng = np.random.default_rng(0)
    Z = np.column_stack([rng.normal(3.0, 2.0, 500), np.full(500, 7.0)])
    s = NormalizationStats.fit(Z, std_floor=1e-3)
    np.testing.assert_allclose(s.mean, Z.mean(0), atol=1e-12)
    assert s.std[1] == 1e-3
    np.testing.assert_allclose(s.denormalize(s.normalize(Z)), Z, atol=1e-12)
    np.testing.assert_allclose(s.normalize(Z)[:, 0].std(), 1.0, atol=1e-12)
    r = NormalizationStats.from_dict(s.to_dict())
    np.testing.assert_array_equal(r.std, s.std)
    with pytest.raises(ValueError, match="finite"):
        NormalizationStats.fit(np.array([[np.nan]]))


def test_flightlog_extras_round_trip(tmp_path):
    a = _rotation_flight(n=50)
    b = _named("plain", n=30)
    path = write_dataset(tmp_path / "d.parquet", [a, b], dt=0.01, seed=0, command="test")
    flights, meta = read_dataset(path)
    np.testing.assert_array_equal(flights[0].extras["vbat"], a.extras["vbat"])
    assert flights[1].extras == {} and meta["extras"] == ["vbat"]
    np.testing.assert_array_equal(flights[0].x, a.x)
    with pytest.raises(ValueError, match="extras"):
        FlightLog(a.t, a.x, a.u, extras={"vbat": np.zeros(3)})


def test_window_rows_order_phase_then_start():
    rows = window_rows(3, 14, 2, step=3)   # 11 samples, windows spanning 6 rows: offsets 0..4
    np.testing.assert_array_equal(rows, [[3, 6, 9], [6, 9, 12], [4, 7, 10], [7, 10, 13], [5, 8, 11]])
    np.testing.assert_array_equal(window_rows(0, 7, 2, every=2), [[0, 1, 2], [2, 3, 4], [4, 5, 6]])
    assert window_rows(0, 6, 2, step=3).shape == (0, 3)
    with pytest.raises(ValueError, match="step"):
        window_rows(0, 10, 1, step=0)


def test_regular_runs_tolerance_segments_and_bad_stamps():
    t = np.arange(40) * 0.01
    t[10:] += 0.0049          # 1.49 dt: inside rel_tol 0.5, a break at 0.25
    t[20:] += 0.01            # 2 dt
    t[30] = np.nan            # a NaN stamp breaks both of its steps
    f = FlightLog(t, np.zeros((40, 13)), np.zeros((40, 4)), meta={"segments": [[0, 15], [15, 40]]})
    assert regular_runs(f, 0.01, 0.25) == [(0, 10), (10, 15), (15, 20), (20, 30), (31, 40)]
    assert regular_runs(f, 0.01, 0.5) == [(0, 15), (15, 20), (20, 30), (31, 40)]
    clean = FlightLog(np.where(np.isnan(t), t[29] + 0.01, t), f.x, f.u)
    assert regular_runs(clean, None, 0.25) == [(0, 10), (10, 20), (20, 40)]   # at the median step
    assert regular_runs(f, None, 0.25) == []   # NaN median step: nothing is regular
    assert regular_runs(f.slice(0, 1)) == []
    with pytest.raises(ValueError, match="rel_tol"):
        regular_runs(f, 0.01, -0.1)


def test_subsample_stride_needs_an_integer_ratio():
    f = _named("s", n=10)
    assert subsample_stride(f, 0.05) == 5 and subsample_stride(f, 0.01) == 1
    with pytest.raises(ValueError, match="integer multiple"):
        subsample_stride(f, 0.015)
