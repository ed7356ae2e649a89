"""Recorded MPC replays (almpc.benchmarks.replay), `almpc bench mpc` on them, the acados script alone."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from almpc.benchmarks import mpc as bench
from almpc.benchmarks import replay as rp

REPO = Path(__file__).resolve().parents[2]
SPEC = rp.FlightSpec("paper250", "payload", "circle", duration=1.5)  # 150 solves


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("replays")


@pytest.fixture(scope="module")
def replay(cache):
    return rp.load_or_record(SPEC, cache=cache)


def test_recording_has_one_row_per_solve_with_the_solver_inputs(replay):
    a = replay.arrays
    K = len(replay)
    assert K == 150  # 1.5 s at 100 Hz, one solve per control step
    assert a["x_ref"].shape == (K, 21, 13) and a["u_ref"].shape == (K, 20, 4)
    assert a["weights"].shape == (K, 21, 13) and a["W"].shape == (K, 10, 32) and a["b"].shape == (K, 10)
    assert a["reset"][0] and not a["reset"][1:].any()  # one reset, at the start
    np.testing.assert_allclose(a["shift"][1:], 0.2, rtol=1e-12)  # 10 ms control period / 50 ms interval
    assert np.all(a["status"] == "success")
    # the online learner and the UT weights really change the inputs from solve to solve
    assert np.ptp(a["W"], axis=0).max() > 0 and np.ptp(a["weights"], axis=0).max() > 0


def test_replay_into_a_fresh_solver_reproduces_the_flights_u0(replay):
    # same code and the same inputs in the same order: the recorded u0 to round-off (observed: exactly)
    row = rp.replay_into(rp.make_solver(replay), replay, warmup=10)
    assert row["u0_max_abs_diff"] <= 1e-12
    assert row["solves"] == 140 and row["statuses"] == {"success": 150}
    assert row["active_bounds_share"] == 0.0  # this first 1.5 s of the circle: no bound active


def test_replay_reproduces_the_u0_with_active_bounds_too(cache):
    active = rp.load_or_record(rp.parse_flights("transposed_parabola", duration=1.5)[0], cache=cache)
    row = rp.replay_into(rp.make_solver(active), active, warmup=10)
    assert row["active_bounds_share"] > 0.5 and row["qp_ipm_iterations_mean_when_active"] > 1
    assert row["u0_max_abs_diff"] <= 1e-12  # the IPM path is as deterministic (fresh solver)
    assert 0 <= row["active_bounds_share"] <= 1 and row["qp_ipm_iterations_mean"] >= 0
    assert 0 < row["linearize_ms_median"] and 0 < row["assembly_ms_median"] and 0 < row["qp_ms_median"]
    assert row["linearize_ms_median"] + row["qp_ms_median"] < row["rti_ms_median"]


def test_replay_detects_a_changed_input(replay):
    # the check above can fail: one perturbed last layer changes that solve's u0
    arrays = {k: v.copy() for k, v in replay.arrays.items()}
    arrays["b"][50] += 0.05
    row = rp.replay_into(rp.make_solver(replay), rp.Replay(replay.spec, arrays), warmup=10)
    assert row["u0_max_abs_diff"] > 1e-6


def test_cached_replay_loads_equal_and_recorder_detaches(replay, cache):
    again = rp.load_or_record(SPEC, cache=cache)
    assert len(list(cache.glob(f"{SPEC.vehicle}_{SPEC.scenario}_{SPEC.reference}_*.npz"))) == 1
    for k, v in replay.arrays.items():
        np.testing.assert_array_equal(again.arrays[k], v)
    solver = rp.make_solver(replay)
    recorder = rp.SolverRecorder().attach(solver)
    assert {"solve", "shift", "reset"} <= set(vars(solver))
    recorder.detach()
    assert not {"solve", "shift", "reset"} & set(vars(solver))  # back to the class's methods


def test_parse_flights_names_and_errors():
    assert rp.parse_flights(None) == rp.DEFAULT_FLIGHTS
    (spec,) = rp.parse_flights("lemniscate", duration=3.0)
    assert (spec.scenario, spec.reference, spec.duration) == ("wind", "lemniscate", 3.0)
    assert rp.parse_flights("crazyflie/default/circle")[0].vehicle == "crazyflie"
    with pytest.raises(ValueError, match="flights"):
        rp.parse_flights("a/b")
    with pytest.raises(ValueError, match="warmup"):
        rp.replay_into(None, rp.Replay(SPEC, {"x0": np.zeros((5, 13))}), warmup=5)


def test_bench_mpc_defaults_to_the_replays(replay, cache, capsys, monkeypatch):
    monkeypatch.setattr(rp, "cache_dir", lambda: cache)  # the fixture's recording
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    bench.add_arguments(parser)
    args = parser.parse_args(["--json", "--flights", "circle", "--duration", "1.5", "--warmup", "10"])
    assert args.models == "replays"
    cores = os.sched_getaffinity(0)
    try:
        assert bench.run(args) == 0
    finally:
        os.sched_setaffinity(0, cores)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    (row,) = out["results"]
    assert row["model"] == "paper250 trained mlp-14-64-32-32-10 replay payload/circle"
    assert row["u0_max_abs_diff"] <= 1e-12 and out["rti_ms_median"] == row["rti_ms_median"]


def test_acados_script_json_keys_and_skipped_without_acados(replay, cache):
    env = {k: v for k, v in os.environ.items() if k != "ALMPC_ACADOS_PYTHON"}
    env["ALMPC_CACHE_DIR"] = str(cache.parent)  # replays live in <cache dir>/replays
    (cache.parent / "replays").mkdir(exist_ok=True)
    for f in cache.glob("*.npz"):
        target = cache.parent / "replays" / f.name
        if not target.exists():
            target.symlink_to(f)
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "acados_side_by_side.py"), "--json",
                           "--reference", "circle", "--duration", "1.5", "--warmup", "10", "--rounds", "1",
                           "--almpc-python", sys.executable], capture_output=True, text=True, env=env,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip())
    assert {"almpc_rti_ms_median", "almpc_rti_ms_p99", "acados_rti_ms_median", "ratio_almpc_over_acados",
            "reference", "replays"} <= set(out)
    assert out["acados"].startswith("skipped (") and out["acados_rti_ms_median"] is None
    assert out["ratio_almpc_over_acados"] is None and out["almpc_rti_ms_median"] > 0
    assert out["replays"][0]["almpc"]["rti_ms_median"] == out["almpc_rti_ms_median"]


def test_the_whole_controller_fed_the_flights_estimates_starts_on_the_recorded_inputs(replay):
    # The first step is the recording's exactly (same controller, estimate, time); from then on the UT
    # and the learner get the recorded u0 as applied thrusts, not the flight's measured ones, and the
    # MPC's inputs drift apart a little.
    ctrl = rp.make_controller_for(replay)
    steps = rp.control_steps(ctrl, replay, 0, 40)
    assert steps["du"][0] <= 1e-12 and np.max(steps["du"][1:]) > 0
    assert np.all(steps["du"] < 0.05)  # still the same flight (thrusts of ~0.6 N)
    assert np.all(steps["total"] >= steps["update"] + steps["unscented"] + steps["mpc"])
    assert np.all(steps["update"][6:] > 0) and np.all(steps["unscented"] > 0)
    summary = rp.summarize_control(steps, 10)
    assert summary["steps"] == 30 and summary["step_ms_median"] <= summary["step_ms_p99"]
    nominal = rp.make_controller_for(replay, "nominal", qp_backend="boxipm")
    assert nominal.inner.solver.qp_backend == "BoxIpmQP"
    n_steps = rp.control_steps(nominal, replay, 0, 20)
    assert np.all(n_steps["update"] == 0) and np.all(np.isfinite(n_steps["total"]))


def test_another_network_replays_the_same_sequence_with_its_own_last_layer(replay):
    from almpc.systems.vehicles import PAPER_QUADROTOR

    other = bench.hover_linear_network((64, 64, 32), 0.05, PAPER_QUADROTOR, 0)
    moved = replay.with_model(other)
    assert moved.model is other and replay.model is not other  # the recording itself is unchanged
    assert moved.arrays["W"].shape == (len(replay), 10, 32)
    assert np.all(moved.arrays["W"] == other.last_layer[0])
    np.testing.assert_array_equal(moved.arrays["x0"], replay.arrays["x0"])
    row = rp.replay_into(rp.make_solver(moved), moved, warmup=10)
    assert row["statuses"] == {"success": len(replay)}
    ctrl = rp.make_controller_for(moved)
    assert ctrl.model is other
    steps = rp.control_steps(ctrl, moved, 0, 10)
    assert np.all(np.isfinite(steps["total"]))


def test_the_crazyflie_replay_reproduces_its_u0(cache):
    """The shipped Crazyflie model (thrust inputs, 10 ms step: five model steps per 50 ms interval)
    on its gusty hover: recorded, and replayed into a fresh solver to the recorded u0."""
    spec = rp.dataclasses.replace(rp.CRAZYFLIE_FLIGHT, duration=0.5)
    cf = rp.load_or_record(spec, cache=cache)
    solver = rp.make_solver(cf)
    assert len(cf) == 50 and solver.steps_per_interval == 5 and cf.arrays["W"].shape == (50, 10, 32)
    row = rp.replay_into(solver, cf, warmup=5)
    assert row["u0_max_abs_diff"] <= 1e-12 and row["statuses"] == {"success": 50}


def _side_by_side_module():
    import importlib.util

    path = REPO / "benchmarks" / "acados_side_by_side.py"
    spec = importlib.util.spec_from_file_location("acados_side_by_side", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("reference", ["circle", "crazyflie/wind_gust/hover"])
@pytest.mark.parametrize("form", ["sx", "mx"])
def test_the_acados_side_builds_the_step_almpc_plans_with(tmp_path, monkeypatch, reference, form):
    """The replay worker's problem file + ``casadi_network`` (run here with the project's CasADi: the
    acados side's code path) give almpc's planning step: the network alone for paper250, the network
    plus the rigid body's input path (``InputPriorDynamics``) for the Crazyflie model: to 1e-10 per
    model step and 1e-9 per shooting interval, at 16 random states and inputs over the whole thrust
    range."""
    import casadi as ca

    monkeypatch.setenv("ALMPC_CACHE_DIR", str(tmp_path))
    sbs = _side_by_side_module()
    args = argparse.Namespace(models=None, reference=reference, duration=0.3, problem=str(tmp_path))
    _, problems, _ = sbs._replay_worker(args)
    with np.load(problems[0]) as prob:
        prob = {k: prob[k] for k in prob.files}
    crazyflie = reference.startswith("crazyflie")
    assert bool(prob["input_prior"]) == crazyflie
    assert int(prob["steps_per_interval"]) == (5 if crazyflie else 1)
    x, u, p, x_next, F, p_value = sbs.casadi_network(prob, ca, form)
    interval = ca.Function("interval", [x, u, p], [x_next])
    checks = list(zip(prob["x_check"], prob["u_check"], strict=True))
    one = np.array([np.asarray(F(xc, uc, p_value)).ravel() for xc, uc in checks])
    whole = np.array([np.asarray(interval(xc, uc, p_value)).ravel() for xc, uc in checks])
    assert np.max(np.abs(one - prob["x_next_check"])) <= 1e-10
    assert np.max(np.abs(whole - prob["x_interval_check"])) <= 1e-9
    if crazyflie:  # the prior changes the step: the network alone is far from it
        from almpc.models import shipped_model

        alone = shipped_model("crazyflie", "discrete").step(prob["x_check"], prob["u_check"])
        assert np.max(np.abs(alone - prob["x_next_check"])) > 1e-3
