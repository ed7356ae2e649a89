"""The fault table: the recovery metric on synthetic errors with known answers, and a tiny real run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from almpc.experiments import faults, paper

DT = 0.01


def _errors():
    """0.01 m before the fault at 5 s, 0.1 m for 1 s after it, 0.01 m again after 6 s."""
    t = np.arange(1000) * DT
    e = np.where((t >= 5.0) & (t < 6.0 - 1e-9), 0.1, 0.01)
    return t, e


def test_recovery_time_is_when_the_trailing_rms_gets_back_under_twice_the_pre_fault_rmse():
    t, e = _errors()
    r = faults.recovery(t, e, 5.0)
    assert r["pre_fault_rmse_m"] == pytest.approx(0.01, rel=1e-12)
    assert r["threshold_m"] == pytest.approx(0.02, rel=1e-12)
    assert r["max_deviation_m"] == pytest.approx(0.1, rel=1e-12)
    # the 0.5 s (50-step) window holds k steps of 0.1 m and 50 - k of 0.01 m: its RMS is under 0.02
    # for k <= 1, first in the window ending at step 648 (last 0.1 m step: 599) -> 6.48 s - 5 s
    assert r["recovered"] and r["recovery_s"] == pytest.approx(1.48, abs=1e-9)


def test_recovery_edge_cases():
    t, e = _errors()
    calm = faults.recovery(t, np.full_like(t, 0.01), 5.0)
    assert calm["recovered"] and calm["recovery_s"] == 0.0  # never left the track
    still_off = e.copy()
    still_off[t >= 9.0] = 0.5
    r = faults.recovery(t, still_off, 5.0)
    assert not r["recovered"] and math.isnan(r["recovery_s"]) and r["max_deviation_m"] == 0.5
    crashed = faults.recovery(t, e, 5.0, completed=False)
    assert not crashed["recovered"] and math.isnan(crashed["recovery_s"])
    nonfinite = e.copy()
    nonfinite[-1] = np.nan  # a non-finite error is off track
    assert not faults.recovery(t, nonfinite, 5.0)["recovered"]


def test_cells_skip_learner_faults_for_controllers_that_do_not_learn():
    cells = list(faults.fault_cells(("nan_burst", "lr_shock:factor=10"), ("hover",)))
    assert [c for f, _, c in cells if f == "nan_burst"] == list(paper.PAPER_CONTROLLERS)
    assert [c for f, _, c in cells if f.startswith("lr_shock")] == ["static_ol", "adaptive"]
    with pytest.raises(ValueError, match="unknown fault"):
        list(faults.fault_cells(("fire",), ("hover",)))


def test_tiny_fault_run_counts_the_injected_faults_and_states_the_goals(tmp_path):
    cfg = paper.ExperimentConfig(out=str(tmp_path), duration=0.4, seeds=1, controllers=("static", "adaptive"),
                                 params={"faults": ("nan_burst:t=0.2,steps=3",), "references": ("hover",)})
    rows, md = paper.run_experiment("faults", cfg)
    assert [(r["variant"], r["controller"]) for r in rows] == [("nan_burst:t=0.2,steps=3", "static"),
                                                               ("nan_burst:t=0.2,steps=3", "adaptive")]
    for r in rows:
        assert r["crashed"] == 0 and r["count_estimates_rejected"] == 3 and r["count_faults_injected"] == 3
        assert r["n_estimates_rejected"] == 3 and r["learner_nonfinite"] == 0
    text = md.read_text()
    assert "estimates_rejected 3" in text and "No crash: met" in text
    with pytest.raises(ValueError, match="references"):
        faults.run_faults(cfg, references=("line",))


def test_the_default_faults_leave_out_what_the_learner_cannot_take():
    """lr_shock multiplies SGD's learning rate: with the Kalman or RLS learner the default list drops
    it, and naming it fails before any flight (it failed minutes into a run before)."""
    from almpc.experiments import soak
    from almpc.flight.faults import FAULT_NAMES

    assert faults.faults_for("sgd") == FAULT_NAMES
    for learner in ("kalman", "rls"):
        assert faults.faults_for(learner) == tuple(f for f in FAULT_NAMES if f != "lr_shock")
        assert faults.faults_for(learner, ["nan_burst", "learner_shock"]) == ("nan_burst", "learner_shock")
        with pytest.raises(ValueError, match="--faults: lr_shock:factor=10 multiplies the SGD learner"):
            faults.faults_for(learner, ["nan_burst", "lr_shock:factor=10"])
        assert soak.soak_faults(learner) == tuple(f for f in soak.SOAK_FAULTS if f != "lr_shock")
    assert soak.soak_faults("sgd") == soak.SOAK_FAULTS
    assert paper.ExperimentConfig(out="unused").flown_learner == paper.PAPER_LEARNER == "sgd"
    assert paper.ExperimentConfig(out="unused", learner="kalman", options={"learner": "rls"}).flown_learner \
        == "rls"  # --options wins, as the flights' ActiveLearningOptions take it
    cfg = paper.ExperimentConfig(out="unused", seeds=1, learner="kalman",
                                 params={"faults": ("lr_shock",), "references": ("hover",)})
    with pytest.raises(ValueError, match="--faults: lr_shock"):
        paper.run_experiment("faults", cfg)


def test_the_failure_list_leaves_out_counters_that_are_not_failures():
    row = {"count_mpc_success": 1190, "count_learner_extrapolated_updates": 1185, "count_mpc_qp_failed": 2,
           "count_mpc_qp_failed_std": 0.0, "count_estimates_rejected": 0}
    assert faults._failures(row) == "mpc_qp_failed 2"
    assert faults._failures({"count_mpc_success": 5}) == "none"
    # the same rule as the flight's failure counts: run lengths and injected faults are not failures
    row = {"count_faults_injected": 3, "count_estimates_rejected": 3,
           "count_estimates_rejected_longest_run": 3, "count_estimates_stale_longest_run": 2}
    assert faults._failures(row) == "estimates_rejected 3"


def test_the_recovery_goal_is_not_measured_without_static_and_compares_with_it():
    def row(controller, recovery, recovered=1.0):
        return {"reference": "hover", "variant": "nan_burst", "controller": controller, "crashed": 0,
                "seeds": 3, "completed": 3, "learner_nonfinite": 0, "recovered": recovered,
                "recovery_s": recovery}

    assert "(0 fault/reference pairs): not measured" in faults.fault_goals([row("adaptive", 0.5)])
    assert "(1 fault/reference pairs): met" in faults.fault_goals([row("adaptive", 0.5), row("static", 0.5)])
    later = faults.fault_goals([row("adaptive", 0.9), row("static", 0.5)])
    assert "**not met** in 1: hover/nan_burst" in later
    # every Adaptive seed crashed (no completed flight: NaN fraction and time), read back from strict
    # JSON (null): not back on track, where Static was
    import json

    from almpc.io import dumps_strict

    crashed = {**row("adaptive", float("nan"), float("nan")), "crashed": 3, "completed": 0}
    goals = faults.fault_goals(json.loads(dumps_strict([crashed, row("static", 0.5)])))
    assert "**not met** in 1: hover/nan_burst (Adaptive recovered 0/3, n/a s" in goals
    assert "No crash: **not met** in 1 cells: hover/nan_burst/adaptive (3/3)" in goals


def test_a_table_drawn_from_strict_json_shows_a_missing_number_as_n_a():
    """Rows read back from an experiment's JSON carry null for a NaN (a crashed seed's recovery)."""
    import json

    from almpc.io import dumps_strict

    row = {"reference": "hover", "variant": "rotor_loss", "controller": "adaptive", "crashed": 0, "seeds": 3,
           "completed": 3, "learner_nonfinite": 0, "recovered": 0.0, "recovery_s": float("nan"),
           "max_deviation_m": 1.17}
    table = faults.faults_table(json.loads(dumps_strict([row])))
    assert "| 0/3 | n/a | 1.17 |" in table and "None" not in table
