"""Diverged rollout windows: counted per model and horizon, shown as such, never averaged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.evaluation.prediction import ConstantVelocityPredictor
from almpc.evaluation.rollout import DIVERGED_V, DIVERGED_W, diverged_windows
from almpc.evaluation.tables import evaluate, format_markdown, format_table, format_wins, win_counts

from .synthetic import DT, constant_velocity_flight

T, STRIDE_S = 200, 0.1  # 2 s at 1 m/s along x: p_x = t; window starts every 10 samples


class BlowUp:
    """Exact constant-velocity kinematics until ``p_x`` passes ``threshold`` (or, ``below``, is under
    it); then v is multiplied by 1e200 per step: 1e200 m/s (finite, past the envelope), then inf."""

    dt = None

    def __init__(self, name: str, threshold: float, below: bool = False, v_offset: float = 0.0):
        self.name, self.threshold, self.below, self.v_offset = name, threshold, below, v_offset
        self._cv = ConstantVelocityPredictor()

    def at_dt(self, dt):
        self._cv = ConstantVelocityPredictor(dt=dt)
        return self

    def inputs(self, flight):
        return flight.u

    def step(self, x, u):
        out = self._cv.step(x, u)
        out[:, 3] += self.v_offset
        hit = x[:, 0] < self.threshold if self.below else x[:, 0] > self.threshold
        out[hit, 3:6] = x[hit, 3:6] * 1e200
        return out


def _flight():
    return constant_velocity_flight(v=(1.0, 0.0, 0.0), w=(0.0, 0.0, 0.0), T=T, name="line")


def _diverged_starts(H: int, first_bad: int = 101) -> list[int]:
    """Windows k (stride 10, k + H <= T - 1) whose rollout feeds a state with p_x = (k + j) dt > 1.005
    into a step, j = 0..H-1: k + H - 1 >= first_bad."""
    return [k for k in range(0, T - H, 10) if k + H - 1 >= first_bad]


def test_diverged_window_definition_bounds_and_nonfinite():
    pred = np.zeros((5, 3, 13))
    pred[1, 2, 3] = DIVERGED_V * 1.01          # speed past the bound
    pred[2, 0, 10:13] = DIVERGED_W / np.sqrt(3) * 0.99  # ||w|| just inside: kept
    pred[3, 1, 6] = np.nan                     # a non-finite quaternion
    pred[4, 2, 0] = np.inf                     # a non-finite position
    pred[0, :, 3:6] = DIVERGED_V / np.sqrt(3) * 0.99  # ||v|| just under the bound
    pred[1, 0, 10] = DIVERGED_W * 1.01        # and a rate past it in the same window
    np.testing.assert_array_equal(diverged_windows(pred), [False, True, False, True, True])


def test_blowup_windows_are_counted_and_the_finite_ones_stay_exact():
    flight = _flight()
    ev = evaluate({"blowup": BlowUp("blowup", 1.005)}, [flight], (0.1, 0.5), stride_s=STRIDE_S)
    for h, H in ((0.1, 10), (0.5, 50)):
        s = ev.summary("blowup", h)
        bad = _diverged_starts(H)
        total = len(range(0, T - H, 10))
        assert (s.diverged, s.windows, s.windows_total) == (len(bad), total - len(bad), total)
        np.testing.assert_array_equal(ev.errors["blowup"][0][str(h)].diverged_starts, bad)
        assert s.v_rmse == 0.0 and s.w_rmse == 0.0  # the finite windows are exact: nothing leaked in
    named = ev.diverged_windows()["blowup"]  # each window by flight and start, per horizon
    for h, H in (("0.1", 10), ("0.5", 50)):
        assert [r["start_row"] for r in named[h]] == _diverged_starts(H)
        assert all(r["flight"] == "line" and r["start_s"] == pytest.approx(r["start_row"] * DT)
                   for r in named[h])
    pooled = ev.pooled()["blowup"]["0.5"]  # what the JSON carries
    assert pooled["diverged"] == 9 and pooled["windows"] == 6 and pooled["windows_total"] == 15
    json.dumps(ev.pooled(), allow_nan=False)  # strict JSON: no NaN, no inf


def test_tables_read_diverged_in_k_of_n_windows_never_a_huge_number():
    flight = _flight()
    ev = evaluate({"blowup": BlowUp("blowup", 1.005), "cv": ConstantVelocityPredictor()}, [flight],
                  (0.5,), stride_s=STRIDE_S)
    text = format_table(ev)
    assert "diverged in 9 of 15 windows; finite 6: 0.000 +- 0.000" in text
    assert "diverged in 9 of 15 windows; finite 6: 0.000" in text.splitlines()[-2]  # pooled row
    assert "e+" not in text and "inf" not in text
    assert "|v| > 100 m/s" in text.splitlines()[-1]  # the definition is stated under the table
    md = format_markdown(ev, 0.5)
    assert md.count("diverged in 9 of 15 windows") == 4 and "e+" not in md  # v and w, group and pooled
    # a model that diverges on every window: no value at all, just the count
    ev_all = evaluate({"blowup": BlowUp("blowup", -1.0)}, [flight], (0.5,), stride_s=STRIDE_S)
    assert "diverged in 15 of 15 windows  " in format_table(ev_all) + "  "
    assert "finite" not in format_table(ev_all).splitlines()[2]


def test_win_counts_compare_only_windows_where_both_are_finite():
    # "discrete" diverges on k >= 60 (0.5 s windows), "continuous" on k <= 20 and is biased everywhere:
    # both are finite on k = 30, 40, 50 only.
    flight = _flight()
    models = {"discrete": BlowUp("discrete", 1.005),
              "continuous": BlowUp("continuous", 0.205, below=True, v_offset=0.01)}
    ev = evaluate(models, [flight], (0.5,), stride_s=STRIDE_S)
    assert ev.summary("discrete", 0.5).diverged == 9 and ev.summary("continuous", 0.5).diverged == 3
    c = win_counts(ev, 0.5)
    assert c == {"v": 1, "w": 0, "groups": 1, "v_windows": 3, "w_windows": 0, "windows_compared": 3,
                 "windows_excluded": 12}
    line = format_wins(ev, 0.5)
    assert "over the 3 windows where both are finite; 12 left out" in line and "3/3 windows for v" in line
    # nothing finite in common: no group is compared, nothing is counted as a win
    models["continuous"] = BlowUp("continuous", 0.6, below=True)
    ev = evaluate(models, [flight], (0.5,), stride_s=STRIDE_S)
    assert win_counts(ev, 0.5) == {"v": 0, "w": 0, "groups": 0, "v_windows": 0, "w_windows": 0,
                                   "windows_compared": 0, "windows_excluded": 15}


def test_cli_json_and_text_show_divergence(tmp_path, capsys, monkeypatch):
    from almpc.cli import evaluate_prediction, main
    from almpc.data.flightlog import write_dataset

    data = write_dataset(tmp_path / "line.parquet", [_flight()], dt=DT, seed=0, command="test")

    def predictors(vehicle, args):
        return ({"discrete": BlowUp("discrete", 1.005),
                 "continuous": BlowUp("continuous", 0.205, below=True, v_offset=0.01),
                 "constant_velocity": ConstantVelocityPredictor()}, {}, {})

    monkeypatch.setattr(evaluate_prediction, "build_predictors", predictors)
    argv = ["evaluate-prediction", "--vehicle", "paper250", "--data", str(data), "--horizons", "0.5"]
    assert main(argv + ["--json", "--quiet"]) == 0
    out, err = capsys.readouterr()
    result = json.loads(out)
    assert result["models"]["discrete"]["0.5"]["diverged"] == 9
    assert result["models"]["discrete"]["0.5"]["windows_total"] == 15
    assert result["models"]["constant_velocity"]["0.5"]["diverged"] == 0
    assert result["wins"]["0.5"]["windows_compared"] == 3
    assert "diverged" in result["definition"]
    assert "warning: discrete diverged in 9 of 15 windows at 0.5 s" in err
    starts = [r["start_row"] for r in result["diverged_windows"]["discrete"]["0.5"]]
    assert starts == _diverged_starts(50) and "constant_velocity" not in result["diverged_windows"]
    assert "discrete: diverged windows: line from 0.60 s, line from 0.70 s" in err and "and 4 more" in err
    assert main(argv + ["--quiet"]) == 0
    out = capsys.readouterr().out
    assert "diverged in 9 of 15 windows" in out and "over the 3 windows where both are finite" in out


@pytest.mark.parametrize("h", [0.1, 0.5])
def test_windows_started_are_the_same_for_every_model(h):
    flight = _flight()
    ev = evaluate({"a": BlowUp("a", 1.005), "b": ConstantVelocityPredictor()}, [flight], (h,),
                  stride_s=STRIDE_S)
    assert ev.summary("a", h).windows_total == ev.summary("b", h).windows_total
