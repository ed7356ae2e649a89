"""The NanoBench metric (mean error norms at h = 1..50 steps, windows at every row) against
hand-computed references on synthetic flights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.evaluation.error_norms import (
    QUANTITIES,
    attitude_angle,
    evaluate_error_norms,
    flight_error_norms,
    format_error_norms,
)
from almpc.evaluation.prediction import ConstantVelocityPredictor
from almpc.geometry import quaternion as qt

from .synthetic import DT, constant_velocity_flight
from .test_divergence import BlowUp


class RateGrowth:
    """Constant-velocity kinematics whose held rate grows by (1 + eps) per step (w along z only)."""

    name, dt = "rate_growth", None

    def __init__(self, eps: float, dt: float | None = None):
        self.eps, self.dt = eps, dt

    def at_dt(self, dt):
        return RateGrowth(self.eps, dt)

    def inputs(self, flight):
        return flight.u

    def step(self, x, u):
        out = ConstantVelocityPredictor(dt=self.dt).step(x, u)
        out[:, 10:13] *= 1.0 + self.eps
        return out


def test_attitude_angle_is_the_geodesic_angle():
    rng = np.random.default_rng(3)
    q1, q2 = rng.standard_normal((20, 4)), rng.standard_normal((20, 4))
    q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    np.testing.assert_allclose(attitude_angle(q1, q2), qt.angle_between(q1, q2), atol=1e-7)
    np.testing.assert_allclose(attitude_angle(q2, -q2), 0.0, atol=1e-6)  # q and -q: one orientation


def test_constant_velocity_under_constant_acceleration_two_flights_hand_computed():
    # p error a (h dt)^2 / 2, v error a h dt, no rate or attitude error; windows at every row of
    # each flight (T - h of them), never across the two flights.
    (ta, aa), (tb, ab) = (60, 1.0), (100, 3.0)
    fa = constant_velocity_flight((0.5, 0, 0), (0, 0, 0.4), T=ta, name="a", accel=(aa, 0, 0))
    fb = constant_velocity_flight((0.5, 0, 0), (0, 0, 0.4), T=tb, name="b", accel=(0, ab, 0))
    ev = evaluate_error_norms({"cv": ConstantVelocityPredictor()}, [fa, fb], steps=50)
    assert ev.step_s == DT and ev.key(10) == "0.1" and ev.key(50) == "0.5" and ev.key(3) == "0.03"
    for h in (1, 7, 10, 50):
        s = ev.summary("cv", h)
        na, nb = ta - h, tb - h
        assert (s["windows"], s["diverged"], s["windows_total"], s["steps"]) == (na + nb, 0, na + nb, h)
        v_ref = (na * aa + nb * ab) * h * DT / (na + nb)
        np.testing.assert_allclose(s["v_error_norm"], v_ref, rtol=1e-5)
        np.testing.assert_allclose(s["p_error_norm"], v_ref * h * DT / 2, rtol=1e-5)
        assert s["w_error_norm"] < 1e-12 and s["attitude_error_rad"] < 1e-6
    assert set(ev.pooled()["cv"]) == {ev.key(h) for h in range(1, 51)}


def test_growing_rate_gives_the_hand_computed_rate_and_attitude_errors():
    w, eps, T = 0.8, 0.01, 80
    flight = constant_velocity_flight((0, 0, 0), (0, 0, w), T=T)
    norms = flight_error_norms(RateGrowth(eps, DT), flight.t, flight.x, flight.u, DT, steps=20)
    for h in (1, 5, 20):
        growth = (1 + eps) ** np.arange(h)  # the rate used in steps 0..h-1
        w_err = w * ((1 + eps) ** h - 1)
        att_err = w * DT * np.sum(growth - 1)
        n = T - h
        assert norms.windows[h - 1] == n
        np.testing.assert_allclose(norms.sums[h - 1] / n, [0.0, 0.0, w_err, att_err], rtol=1e-6, atol=1e-12)


def test_diverged_windows_are_counted_per_horizon_and_left_out():
    flight = constant_velocity_flight((1.0, 0, 0), (0, 0, 0), T=200, name="line")
    ev = evaluate_error_norms({"blowup": BlowUp("blowup", 1.005)}, [flight], steps=50)
    for h in (1, 10, 50):
        # window k (k + h <= 199) feeds p_x = (k + j) dt > 1.005 into a step for some j < h: k + h - 1 >= 101
        bad = [k for k in range(200 - h) if k + h - 1 >= 101]
        s = ev.summary("blowup", h)
        assert (s["diverged"], s["windows"]) == (len(bad), 200 - h - len(bad))
        assert s["v_error_norm"] == 0.0  # the finite windows are exact
    text = format_error_norms(ev)
    assert "diverged in 98 of 199 windows" in text and "e+" not in text  # h = 1: k = 101..198 of 0..198
    json.dumps(ev.pooled(), allow_nan=False)


def test_every_diverged_window_is_named_once_with_its_first_bad_step():
    flight = constant_velocity_flight((1.0, 0, 0), (0, 0, 0), T=200, name="line")
    ev = evaluate_error_norms({"blowup": BlowUp("blowup", 1.005)}, [flight], steps=50)
    rows = ev.diverged_windows()["blowup"]
    # window k first feeds p_x > 1.005 into step j = max(0, 101 - k), so its first bad step is
    # h0 = max(1, 102 - k); it is one of the flight's windows at h0 when k + h0 <= 199 and h0 <= 50
    first = {k: max(1, 102 - k) for k in range(200)}
    expect = [(k, h0) for k, h0 in first.items() if h0 <= 50 and k + h0 <= 199]
    assert [(r["start_row"], round(r["diverged_at_s"] / DT)) for r in rows] == expect
    assert rows[0] == {"flight": "line", "group": rows[0]["group"], "start_row": 52,
                       "start_s": pytest.approx(52 * DT), "diverged_at_s": pytest.approx(50 * DT)}
    assert ev.diverged_windows().get("cv") is None


def test_no_window_gives_none_not_nan():
    flight = constant_velocity_flight((0, 0, 0), (0, 0, 0), T=30)
    ev = evaluate_error_norms({"cv": ConstantVelocityPredictor()}, [flight], steps=50)
    s = ev.summary("cv", 50)
    assert s["windows"] == 0 and all(s[q] is None for q in QUANTITIES)
    with pytest.raises(ValueError, match="steps"):
        evaluate_error_norms({"cv": ConstantVelocityPredictor()}, [flight], steps=0)


def test_cli_metric_nanobench_and_both(tmp_path, capsys, rng):
    from almpc.cli import main
    from almpc.data.flightlog import write_dataset

    from .synthetic import physics_flight

    flights = [physics_flight(rng, T=120, name=f"f{i}") for i in range(2)]
    data = write_dataset(tmp_path / "sim.parquet", flights, dt=DT, seed=0, command="test")
    argv = ["evaluate-prediction", "--vehicle", "paper250", "--data", str(data), "--quiet", "--json",
            "--models", "discrete=/nonexistent.npz"]
    assert main(argv + ["--metric", "nanobench"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["metric"] == "nanobench" and "mean over all windows" in result["definition"]
    hs = result["horizons"]
    assert hs[0] == "0.01" and hs[9] == "0.1" and hs[-1] == "0.5" and len(hs) == 50
    phys, cv = result["models"]["physics"], result["models"]["constant_velocity"]
    for key in ("0.1", "0.5"):
        assert set(QUANTITIES) <= set(phys[key])
        assert all(phys[key][q] < 1e-9 for q in QUANTITIES)  # the flights' own model: exact
        assert phys[key]["windows"] == 2 * (120 - round(float(key) / DT))  # every row, per flight
    assert cv["0.5"]["v_error_norm"] > cv["0.1"]["v_error_norm"] > 0
    assert set(result["per_flight"][0]["models"]["physics"]) == {"0.01", "0.1", "0.5"}
    assert main(argv + ["--metric", "both", "--horizons", "0.1"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert set(both["models"]["physics"]) == {"0.1"} and "v_rmse" in both["models"]["physics"]["0.1"]
    assert both["nanobench"]["models"]["physics"]["0.5"]["v_error_norm"] < 1e-9
    assert main([a for a in argv if a != "--json"] + ["--metric", "nanobench"]) == 0
    text = capsys.readouterr().out
    assert "NanoBench metric" in text and "attitude [rad]" in text
    out_dir = tmp_path / "out"
    assert main(argv + ["--metric", "nanobench", "--out", str(out_dir)]) == 0
    capsys.readouterr()
    assert "## NanoBench metric" in (out_dir / "table.md").read_text()
    saved = json.loads((out_dir / "result.json").read_text())
    assert saved["models"]["physics"]["0.5"]["v_error_norm"] < 1e-9
    with pytest.raises(SystemExit) as exc:  # argparse: one line naming the flag and the choices
        main(argv + ["--metric", "nanobnch"])
    assert exc.value.code == 2 and "argument --metric: invalid choice" in capsys.readouterr().err


def test_start_every_keeps_every_nth_window_start_hand_computed():
    # The same constant acceleration as above: every window has the same v error a h dt, so the mean
    # is unchanged and the window count is ceil((T - h) / n) for starts 0, n, 2n, ... (budget knob).
    T, a = 60, 2.0
    flight = constant_velocity_flight((0.5, 0, 0), (0, 0, 0.4), T=T, accel=(a, 0, 0))
    for n in (1, 4, 7):
        norms = flight_error_norms(ConstantVelocityPredictor(dt=DT), flight.t, flight.x, flight.u, DT,
                                   steps=10, start_every=n)
        for h in (1, 10):
            assert norms.windows[h - 1] == len(range(0, T - h, n))
            np.testing.assert_allclose(norms.sums[h - 1][1] / norms.windows[h - 1], a * h * DT, rtol=1e-5)
    with pytest.raises(ValueError, match="start_every: expected an integer >= 1"):
        flight_error_norms(ConstantVelocityPredictor(dt=DT), flight.t, flight.x, flight.u, DT, start_every=0)
