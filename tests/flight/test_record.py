"""FlightRecord through almpc.flight: logging, the paper's metrics, crash detection, logs kept on
failure, strict JSON, files that read back, seed aggregation that never mixes outcomes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.flight import CrashLimits, FlightFailed, FlightRecord, read_npz, read_parquet
from almpc.sim import Plant, get_scenario
from almpc.systems.vehicles import PAPER_QUADROTOR
from almpc.trajectories import get_reference

from .helpers import ConstantThrust, fly_with


def run(controller, plant, ref, duration, *, limits=None, out=None):
    return fly_with(controller, plant, ref, duration, limits=limits, out=out)


def ideal_plant():
    return Plant(PAPER_QUADROTOR, get_scenario("ideal"), control_dt=0.01)


def test_hover_thrust_in_the_ideal_plant_stays_on_the_reference():
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    r = run(ConstantThrust(1.0), ideal_plant(), ref, 1.0)
    assert not r.crashed and len(r.t) == 100
    np.testing.assert_allclose(r.t, 0.01 * np.arange(100), atol=1e-12)
    assert r.position_rmse_m < 1e-6
    np.testing.assert_allclose(r.u_cmd, PAPER_QUADROTOR.hover_thrust, rtol=1e-12)


def test_metrics_match_their_definitions():
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    r = run(ConstantThrust(1.02), ideal_plant(), ref, 1.0)  # climbs: a known, growing error
    e = np.linalg.norm(r.x_true[:, :3] - r.x_des[:, :3], axis=1)
    # 2 % extra thrust: a = 0.02 g upwards, z error = a t^2 / 2 (t of the logged, pre-step state)
    np.testing.assert_allclose(e, 0.5 * 0.02 * 9.81 * r.t**2, rtol=1e-6, atol=1e-9)
    assert r.position_rmse_m == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    np.testing.assert_allclose(r.crmse, np.cumsum(e / np.sqrt(3)), rtol=1e-12)
    assert r.window_rmse(0.5) == pytest.approx(np.sqrt(np.mean(e[50:] ** 2)), rel=1e-12)
    s = r.summary()
    assert s["duration_s"] == pytest.approx(1.0) and s["crashed"] is False


def test_ground_contact_is_a_crash_and_stops_the_run(tmp_path):
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR, altitude=0.5)
    r = run(ConstantThrust(0.0), ideal_plant(), ref, 5.0, out=tmp_path / "fall")
    # free fall from 0.5 m: contact after sqrt(2 * 0.5 / g) = 0.319 s
    assert r.crashed and r.crash_reason == "ground contact" and r.status == "crashed"
    assert r.duration_s == pytest.approx(np.sqrt(2 * 0.5 / 9.81), abs=0.02)
    assert r.crash_time_s == pytest.approx(r.t[-1])
    saved = np.load(tmp_path / "fall.npz")
    assert json.loads(str(saved["summary"]))["crashed"] is True
    np.testing.assert_array_equal(saved["x_true"], r.x_true)
    # the crash does not stop the plot or the Parquet log
    assert (tmp_path / "fall.png").stat().st_size > 10_000
    cols, meta = read_parquet(tmp_path / "fall.parquet")
    assert meta["summary"]["status"] == "crashed" and cols["t"].size == len(r.t)


def test_files_read_back_bit_identical(tmp_path):
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    plant = Plant(PAPER_QUADROTOR, get_scenario("default", seed=2), control_dt=0.01)
    r = run(ConstantThrust(1.0), plant, ref, 0.5, out=tmp_path / "a")
    back = read_npz(tmp_path / "a.npz")
    for name in ("t", "x_true", "x_raw", "x_est", "estimate_status", "x_des", "u_applied", "rotor_thrusts"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.summary() == r.summary() and back.status == "completed"
    cols, meta = read_parquet(tmp_path / "a.parquet")
    np.testing.assert_array_equal(cols["est_vz"], r.x_est[:, 5])
    np.testing.assert_array_equal(cols["applied2"], r.u_applied[:, 2])
    assert meta["summary"] == r.summary()


def test_a_crash_far_away_still_plots(tmp_path):
    """A diverging flight (1e30 m) must not overflow the plot (the CLI died there before)."""
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    r = run(ConstantThrust(1.0), ideal_plant(), ref, 0.2)
    r.x_true[-1, :3] = 1e30
    r.x_true[-2, 6:10] = np.nan
    from almpc.flight.plots import plot_flight

    assert plot_flight(r, tmp_path / "far.png").stat().st_size > 10_000


def test_summary_is_strict_json():
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    r = run(ConstantThrust(1.0), ideal_plant(), ref, 0.1)
    assert r.summary()["forward_error_mean"] is None  # no learner: null, never NaN
    text = json.dumps(r.summary(), allow_nan=False)
    assert "NaN" not in text and "Infinity" not in text


def test_distance_from_reference_is_a_crash():
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    r = run(ConstantThrust(1.5), ideal_plant(), ref, 5.0, limits=CrashLimits(max_position_error=0.5))
    assert r.crashed and "from the reference" in r.crash_reason
    assert r.position_error[-1] < 0.5 + 0.05


def test_a_failing_controller_keeps_its_log(tmp_path):
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    with pytest.raises(FlightFailed, match="controller failure") as err:
        run(ConstantThrust(1.0, fail_at=30), ideal_plant(), ref, 1.0, out=tmp_path / "failed")
    saved = np.load(tmp_path / "failed.npz")
    assert saved["t"].shape == (30,)
    assert err.value.record.status == "failed" and "controller failure" in err.value.record.error


def test_nominal_mpc_tracks_a_circle_in_the_default_scenario():
    from almpc.control.controllers import make_controller

    ref = get_reference("circle", vehicle=PAPER_QUADROTOR)
    plant = Plant(PAPER_QUADROTOR, get_scenario("default", seed=0), control_dt=0.01)
    r = run(make_controller("nominal", PAPER_QUADROTOR, ref), plant, ref, 3.0)
    assert isinstance(r, FlightRecord) and not r.crashed
    assert r.position_rmse_m < 0.15
    assert np.all(np.isfinite(r.timings["mpc"]))


def test_rejects_bad_duration():
    ref = get_reference("hover", vehicle=PAPER_QUADROTOR)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="duration"):
            run(ConstantThrust(1.0), ideal_plant(), ref, bad)


def test_payload_mass_scales_with_the_vehicle():
    from almpc.systems.vehicles import CRAZYFLIE

    assert get_scenario("payload", vehicle=PAPER_QUADROTOR).payload_mass == 0.075  # the paper's, exactly
    assert get_scenario("payload", vehicle=CRAZYFLIE).payload_mass == pytest.approx(0.3 * CRAZYFLIE.mass)
    assert get_scenario("payload", vehicle=CRAZYFLIE, payload_mass=0.02).payload_mass == 0.02  # override wins
    assert get_scenario("wind", vehicle=CRAZYFLIE).payload_mass == 0.0
    assert get_scenario("payload").payload_mass == 0.075  # no vehicle: the preset


def test_seed_aggregation_means_stds_and_crash_counts():
    from almpc.experiments.paper import aggregate_seeds, markdown_mean_std

    def row(rmse, crashed, loops, n_mpc_failed=0):
        return {"controller": "a", "scenario": "s", "reference": "r", "position_rmse_m": rmse,
                "crashed": crashed, "crash_reason": "ground contact" if crashed else "",
                "status": "crashed" if crashed else "completed", "loop_rmse_m": loops,
                "n_mpc_failed": n_mpc_failed, "learner_finite": not crashed,
                "crash_time_s": 4.5 if crashed else None,
                "counters": {"mpc_qp_failed": n_mpc_failed, "estimates_rejected_longest_run": n_mpc_failed}}

    seeds = [[row(1.0, False, [1.0, 2.0])], [row(3.0, False, [3.0, 4.0], 2)],
             [row(50.0, True, [9.0, 9.0], 5)]]
    rows = aggregate_seeds(seeds)
    # the crashed seed's (shorter, different) flight is not averaged in; it is counted
    assert rows[0]["position_rmse_m"] == 2.0 and rows[0]["position_rmse_m_std"] == 1.0
    assert rows[0]["crashed"] == 1 and rows[0]["completed"] == 2 and rows[0]["seeds"] == 3
    assert rows[0]["loop_rmse_m"] == [2.0, 3.0] and rows[0]["crash_reasons"] == ["ground contact"]
    assert rows[0]["n_mpc_failed"] == 7 and rows[0]["learner_nonfinite"] == 1  # counters summed
    # by kind in the JSON: summed, a longest run the longest; the crashed seeds' crash times
    assert rows[0]["counters"] == {"mpc_qp_failed": 7, "estimates_rejected_longest_run": 5}
    assert rows[0]["crash_times_s"] == [4.5]
    table = markdown_mean_std(rows)
    assert "2 ± 1" in table and "completed" in table and "n_mpc_failed" in table
    assert "counters" not in table and "crash_time" not in table  # the table keeps the n_* columns
    none_completed = aggregate_seeds([[row(5.0, True, [1.0, 1.0])]])
    assert np.isnan(none_completed[0]["position_rmse_m"]) and "n/a" in markdown_mean_std(none_completed)


def test_setup_options_override_the_learner_fields():
    """``--options '{"learner": "rls"}'`` used to fail with a duplicate keyword (setup.learner)."""
    from almpc.flight import FlightSetup, build
    from almpc.learning.online import RLSLastLayer

    controller = build(FlightSetup(controller="static_ol", options={"learner": "rls", "lr": 1e-3})).controller
    assert isinstance(controller.learner, RLSLastLayer) and controller.options.lr == 1e-3
    controller = build(FlightSetup(controller="static_ol", learner="rls")).controller
    assert isinstance(controller.learner, RLSLastLayer)


def test_rotorpy_plant_through_the_flight_setup():
    """`--plant rotorpy`: the same flight on RotorPy's multirotor agrees with almpc's simulator."""
    pytest.importorskip("rotorpy")
    from almpc.flight import FlightSetup, fly

    ours = fly(FlightSetup("geometric", "default", "circle", duration=1.0))
    theirs = fly(FlightSetup("geometric", "default", "circle", duration=1.0, plant="rotorpy"))
    assert theirs.completed and theirs.meta["plant"] == "rotorpy"
    np.testing.assert_allclose(theirs.x_true[:, :3], ours.x_true[:, :3], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="payload"):
        fly(FlightSetup("geometric", "payload", "circle", duration=0.1, plant="rotorpy"))


def test_a_kept_flight_is_reused_only_with_the_same_setup_and_model_bytes():
    from almpc.experiments.paper import _model_digest, _same_setup
    from almpc.flight import FlightSetup

    setup = FlightSetup("static", "payload", "circle", duration=1.0)
    digest = _model_digest(setup)
    meta = {**json.loads(json.dumps(setup.as_dict())), "model": {"sha256": digest}}
    assert _same_setup(meta, setup, digest)
    assert not _same_setup(meta, setup, "0" * 64)  # another model file
    assert not _same_setup({**meta, "seed": 1}, setup, digest)
    assert not _same_setup(meta, FlightSetup("static", "payload", "circle", duration=1.0, lr=1e-3), digest)
    assert _model_digest(FlightSetup("nominal")) is None


def test_the_kalman_extrapolation_count_is_a_flight_counter_not_a_failure(tmp_path):
    """``learner_extrapolated_updates``: in the record's counters, summary and files (the learner's
    own count), left out of the failure counts the CLI warns about; 0 for SGD."""
    from almpc.flight import FlightSetup, build, fly
    from almpc.flight.record import failure_counts

    setup = FlightSetup(controller="adaptive", scenario="payload", reference="circle", duration=0.6, seed=1)
    flight = build(setup)
    r = fly(setup, flight=flight, out=tmp_path / "k", formats=("npz",))
    count = r.counters["learner_extrapolated_updates"]
    assert count == flight.controller.learner.extrapolated_updates > 0
    assert r.summary()["counters"]["learner_extrapolated_updates"] == count
    assert read_npz(tmp_path / "k.npz").counters["learner_extrapolated_updates"] == count
    assert "learner_extrapolated_updates" not in failure_counts(r.counters)
    assert failure_counts({"learner_extrapolated_updates": 3, "mpc_success": 5, "learner_rolled_back": 1}) \
        == {"learner_rolled_back": 1}
    assert failure_counts({"faults_injected": 2, "estimates_stale": 4, "estimates_stale_longest_run": 4,
                           "estimates_rejected_longest_run": 1, "estimates_rejected": 1}) \
        == {"estimates_stale": 4, "estimates_rejected": 1}
    sgd = fly(FlightSetup(controller="adaptive", reference="circle", duration=0.2, learner="sgd"))
    assert sgd.counters["learner_extrapolated_updates"] == 0


def test_every_counter_is_a_row_of_the_counter_table_in_docs_flight_md():
    """docs/flight.md says what each counter means: one row per key the loop, the MPC, the
    learner and the fault injectors report, and no row for a key that no longer exists."""
    import re
    from pathlib import Path

    from almpc.control.controllers import CONTROLLER_COUNTERS
    from almpc.flight import FlightSetup, fly
    from almpc.flight.guards import EstimateGuard

    doc = (Path(__file__).resolve().parents[2] / "docs" / "flight.md").read_text()
    section = doc.split("## Failure counters")[1].split("\n## ")[0]
    rows = re.findall(r"^\| `(\w+)` \| [^|]+ \| (.+) \|$", section, flags=re.M)
    documented = [key for key, meaning in rows if len(meaning.strip()) > 10]
    assert len(documented) == len(set(documented)) == len(rows)
    keys = {*EstimateGuard(PAPER_QUADROTOR, 0.01).counters, *CONTROLLER_COUNTERS, "faults_injected"}
    assert set(documented) == keys
    flown = fly(FlightSetup("static_ol", "default+nan_estimate:t=0.05", "hover", duration=0.1)).counters
    assert set(flown) == keys  # a learned flight with a fault reports every one of them
