"""`almpc fly` / `sim` / `experiment` as a user meets them: exit codes, strict JSON, outputs checked
before the work, a crash or Ctrl-C that still leaves its log, and one flight path behind them all."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.cli import EXIT_CRASHED, EXIT_INTERRUPTED, EXIT_USAGE, main
from almpc.flight import read_npz


def _json_line(capsys) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, out
    assert "NaN" not in out[0] and "Infinity" not in out[0]
    return json.loads(out[0])


def test_fly_prints_strict_json_with_the_counters(capsys):
    argv = ["fly", "--controller", "nominal", "--reference", "hover", "--duration", "0.5", "--json"]
    assert main(argv) == 0
    s = _json_line(capsys)
    assert s["status"] == "completed" and s["crashed"] is False and s["steps"] == 50
    assert s["forward_error_mean"] is None  # the nominal MPC has no learner: null, not NaN
    assert s["counters"]["estimates_rejected"] == 0 and s["counters"]["applied_input_nonfinite"] == 0


def test_a_crash_exits_3_and_still_writes_summary_and_plot(tmp_path, capsys, monkeypatch):
    from almpc.flight import setup as flight_setup
    from almpc.flight.loop import CrashLimits

    # a crash limit no flight can keep: the first step crashes
    original = flight_setup.fly

    def tight(setup, **kw):
        import dataclasses

        return original(dataclasses.replace(setup, limits=CrashLimits(max_position_error=1e-9)), **kw)

    monkeypatch.setattr(flight_setup, "fly", tight)
    import almpc.flight as flight_pkg

    monkeypatch.setattr(flight_pkg, "fly", tight)
    rc = main(["fly", "--controller", "nominal", "--reference", "circle", "--duration", "1", "--json",
               "--out", str(tmp_path)])
    assert rc == EXIT_CRASHED
    s = _json_line(capsys)
    assert s["crashed"] is True and s["status"] == "crashed" and "from the reference" in s["crash_reason"]
    label = "nominal_default_circle_s0"
    assert (tmp_path / f"{label}.png").stat().st_size > 10_000
    assert read_npz(tmp_path / f"{label}.npz").status == "crashed"


def test_ctrl_c_exits_130_and_keeps_a_log_marked_interrupted(tmp_path, capsys, monkeypatch):
    from almpc.control import geometric

    original, calls = geometric.GeometricController.step, {"n": 0}

    def interrupted(self, t, x, trusted=True):
        calls["n"] += 1
        if calls["n"] > 40:
            raise KeyboardInterrupt
        return original(self, t, x)

    monkeypatch.setattr(geometric.GeometricController, "step", interrupted)
    rc = main(["fly", "--controller", "geometric", "--reference", "hover", "--duration", "2", "--json",
               "--out", str(tmp_path)])
    assert rc == EXIT_INTERRUPTED
    s = _json_line(capsys)
    assert s["interrupted"] is True and s["status"] == "interrupted" and s["crashed"] is False
    assert s["steps"] == 40
    record = read_npz(tmp_path / "geometric_default_hover_s0.npz")
    assert record.interrupted and len(record.t) == 40


@pytest.mark.parametrize("command", [[], ["fly"], ["sim"], ["demo"], ["experiment"], ["train"], ["collect"]])
def test_help_documents_the_exit_codes(command, capsys):
    from almpc.cli import EXIT_OK

    assert (EXIT_OK, EXIT_USAGE, EXIT_CRASHED, EXIT_INTERRUPTED) == (0, 2, 3, 130)  # the documented codes
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == EXIT_OK
    text = " ".join(capsys.readouterr().out.split())  # argparse rewraps the epilog
    for code, meaning in ((EXIT_OK, "completed"), (EXIT_USAGE, "bad input"),
                          (EXIT_CRASHED, "a flight crashed"), (EXIT_INTERRUPTED, "interrupted")):
        assert f"{code} {meaning}" in text, (code, meaning)


@pytest.mark.parametrize(("argv", "flag"), [
    (["--options", '{"foo": 1}'], "--options: unknown key(s) ['foo']; valid keys"),
    (["--options", '{"lr": "fast"}'], "--options: lr expected float"),
    (["--options", "{bad"], "--options: expected a JSON object"),
    (["--options", "[1]"], "--options: expected a JSON object"),
    (["--duration", "inf"], "--duration: expected a finite number in (0, 86400] s"),
    (["--duration", "-1"], "--duration: expected a finite number"),
    (["--seed", "-3"], "--seed: expected an integer >= 0"),
    (["--learner", "sgd", "--lr", "-1"], "--lr: expected a finite number > 0, got -1.0"),
    (["--learner", "sgd", "--lr", "inf"], "--lr: expected a finite number > 0"),
    (["--learner", "sgd", "--batch-size", "0"], "--batch-size: expected an integer >= 1, got 0"),
    (["--learner", "sgd", "--lr", "1e-3", "--options", '{"lr": 0}'],
     "--options: lr: expected a finite number > 0"),
    (["--scenario", "payload+nothing"], "nothing"),
    (["--reference", "spiral"], "--reference: expected one of"),
])
def test_bad_input_is_one_line_naming_the_argument(argv, flag, capsys):
    assert main(["fly", *argv]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and "Traceback" not in err[0]


def test_debug_shows_the_traceback(capsys):
    assert main(["--debug", "fly", "--duration", "inf"]) == EXIT_USAGE
    assert "Traceback" in capsys.readouterr().err


def test_outputs_are_checked_before_any_work(tmp_path, capsys, monkeypatch):
    import almpc.flight.collect  # noqa: F401  (imported before the patch: it must keep the real build)
    from almpc.flight import setup as flight_setup

    def never(*args, **kw):
        raise AssertionError("flew although the output was refused")

    (tmp_path / "flight.parquet").write_text("an earlier run")
    monkeypatch.setattr(flight_setup, "build", never)
    assert main(["sim", "--reference", "hover", "--out", str(tmp_path)]) == EXIT_USAGE
    assert "already holds flight.parquet; pass --force" in capsys.readouterr().err
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["fly", "--out", str(blocker)]) == EXIT_USAGE
    assert "expected a directory" in capsys.readouterr().err
    existing = tmp_path / "data.parquet"
    existing.write_text("x")
    monkeypatch.setattr("almpc.flight.collect.fly_collection", never)
    assert main(["collect", "--out", str(existing), "--no-progress"]) == EXIT_USAGE
    assert "exists; pass --force" in capsys.readouterr().err


def test_a_label_with_a_dot_keeps_its_whole_file_name(tmp_path, capsys):
    """A fault parameter puts a dot into the label; the files used to lose everything after it
    (``..._t-0.npz``: the reference and seed gone, so other flights overwrote them unchecked)."""
    argv = ["fly", "--controller", "geometric", "--reference", "hover", "--duration", "0.2",
            "--scenario", "default+nan_estimate:t=0.1", "--json", "--out", str(tmp_path)]
    assert main(argv) == 0
    capsys.readouterr()
    label = "geometric_default-nan_estimate-t-0.1_hover_s0"
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{label}.{f}" for f in ("npz", "parquet", "png")]
    assert read_npz(tmp_path / f"{label}.npz").counters["faults_injected"] == 1
    assert main(argv) == EXIT_USAGE  # the check before the work looks at the files written
    assert f"already holds {label}.npz" in capsys.readouterr().err


def test_sim_and_fly_are_the_same_flight(tmp_path):
    """One set of defaults: the same arguments give bit-identical records through both commands."""
    args = ["--controller", "static_ol", "--scenario", "payload", "--reference", "circle", "--duration", "1"]
    assert main(["sim", *args, "--out", str(tmp_path / "sim")]) == 0
    assert main(["fly", *args, "--out", str(tmp_path / "fly")]) == 0
    a = read_npz(tmp_path / "sim" / "flight.npz")
    b = read_npz(tmp_path / "fly" / "static_ol_payload_circle_s0.npz")
    for name in ("x_true", "x_est", "u_applied", "forward_error"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize(("command", "scenario"),
                         [("sim", "ideal"), ("sim", "payload"), ("fly", "ideal"), ("demo", "payload")])
def test_the_ut_prior_and_input_delay_come_from_the_scenario_flown(command, scenario, tmp_path, monkeypatch):
    """``almpc sim`` used to take the learned controllers' UT prior (estimate noise) and input-delay
    alignment from the ``default`` scenario whatever ``--scenario`` said; every command now takes
    them from the scenario it flies (``ideal``: no noise (floored at 1e-6), no delay)."""
    from almpc.control.controllers import estimate_std_of
    from almpc.flight import setup as flight_setup
    from almpc.sim import get_scenario

    seen, real_build = [], flight_setup.build

    def build_and_stop(setup, *args, **kw):
        seen.append((setup.scenario, real_build(setup, *args, **kw).controller.options))
        raise KeyboardInterrupt  # the options are what is checked: stop before flying

    monkeypatch.setattr(flight_setup, "build", build_and_stop)
    if command == "demo":  # the demo flies the payload scenario (no --scenario)
        argv = ["demo", "--controller", "static_ua"]
    else:
        argv = [command, "--controller", "static_ua", "--scenario", scenario, "--reference", "hover"]
    assert main([*argv, "--out", str(tmp_path)]) == EXIT_INTERRUPTED
    flown = get_scenario(scenario)
    assert seen[0][0] == scenario
    assert seen[0][1].estimate_std == estimate_std_of(flown)
    assert seen[0][1].input_delay_steps == flown.estimate_delay_steps + flown.command_delay_steps


def test_an_interrupted_experiment_keeps_its_flights_and_resumes(tmp_path, capsys, monkeypatch):
    from almpc.experiments import paper
    from almpc.flight import FlightInterrupted

    flown, real_fly = [], paper.fly

    def fly_then_interrupt(setup, **kw):
        if len(flown) == 2:
            raise FlightInterrupted(real_fly(setup, **kw))
        flown.append(setup.controller)
        return real_fly(setup, **kw)

    monkeypatch.setattr(paper, "fly", fly_then_interrupt)
    argv = ["experiment", "payload", "--out", str(tmp_path), "--duration", "0.3", "--seeds", "1",
            "--controllers", "nominal,static,static_ol"]
    assert main(argv) == EXIT_INTERRUPTED
    assert "--resume" in capsys.readouterr().err
    kept = sorted(p.name for p in (tmp_path / "flights").glob("*.npz"))
    assert kept == ["nominal_payload_circle_s0.npz", "static_payload_circle_s0.npz"]
    flown.clear()
    monkeypatch.setattr(paper, "fly",
                        lambda setup, **kw: flown.append(setup.controller) or real_fly(setup, **kw))
    assert main([*argv, "--resume"]) == 0
    assert flown == ["static_ol"]  # the two kept flights were read back, not flown again
    table = json.loads((tmp_path / "payload.json").read_text())
    assert [r["controller"] for r in table["rows"]] == ["nominal", "static", "static_ol"]
    # the JSON rows carry every counter by kind and the crash time (null: none crashed)
    assert all(r["counters"]["mpc_success"] > 0 and r["crash_times_s"] == [] for r in table["rows"])
    assert all(r["crash_time_s"] is None and "mpc_qp_failed" in r["counters"] for r in table["per_seed"][0])


def test_a_model_that_does_not_fit_the_flight_is_refused_naming_both(tmp_path, capsys):
    """A Crazyflie PWM model on paper250 used to fly (and a PWM model on the Crazyflie, with thrusts
    in newtons). The shipped Crazyflie model takes thrusts (its file carries the identified PWM map it
    was trained through, docs/models.md): a learned controller flies it."""
    from almpc.models.factory import random_discrete_mlp
    from almpc.models.files import save_model

    pwm = str(save_model(random_discrete_mlp(np.random.default_rng(0), (8,), dt=0.01, vehicle="crazyflie",
                                             input_kind="pwm"), tmp_path / "pwm.npz"))
    assert main(["fly", "--model", pwm, "--duration", "0.1"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "vehicle: model 'crazyflie', flight 'paper250'" in err and "input_kind: model 'pwm'" in err
    assert main(["fly", "--vehicle", "crazyflie", "--model", pwm, "--duration", "0.1"]) == EXIT_USAGE
    assert "input_kind: model 'pwm'" in capsys.readouterr().err
    argv = ["fly", "--vehicle", "crazyflie", "--controller", "static", "--duration", "0.2", "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["completed"] and summary["counters"]["mpc_success"] == summary["steps"] == 20
    # the nominal controllers need no learned model: they fly the Crazyflie
    argv = ["fly", "--vehicle", "crazyflie", "--controller", "nominal", "--duration", "0.2", "--json"]
    assert main(argv) == 0


def test_a_model_with_nan_weights_fails_every_solve_and_says_so(capsys):
    """Before: all solves failed silently and `fly` printed crashed false, RMSE 0.0. A file with NaN
    weights is now refused at load (models tests); one built in memory flies on the fallback, and
    the record counts every failed solve and fallback command."""
    from almpc.flight import FlightSetup, fly
    from almpc.models import shipped_model

    model = shipped_model("paper250", "discrete")
    W, b = model.last_layer
    broken = model.with_last_layer(W * np.nan, b) if hasattr(model, "with_last_layer") else None
    if broken is None:
        import dataclasses

        weights = list(model.weights)
        weights[-1] = weights[-1] * np.nan
        broken = dataclasses.replace(model, weights=tuple(weights))
    record = fly(FlightSetup("static", "ideal", "hover", duration=0.3), model=broken)
    steps = len(record.t)
    assert record.counters["mpc_nonfinite_input"] == steps and record.counters["fallback_commands"] == steps
    assert np.all(np.isfinite(record.command))


def _flight_args(*argv):
    import argparse

    from almpc.cli.flight_args import add_flight_arguments

    p = argparse.ArgumentParser()
    add_flight_arguments(p)
    return p.parse_args(list(argv))


@pytest.mark.parametrize(("argv", "flag", "learner"), [
    (("--lr", "1e-3"), "--lr", "kalman"),
    (("--batch-size", "5"), "--batch-size", "kalman"),
    (("--learner", "rls", "--lr", "1e-3"), "--lr", "rls"),
    (("--options", '{"lr": 1e-3}'), "--options lr", "kalman"),
    (("--learner", "sgd", "--options", '{"learner": "kalman", "batch_size": 5}'), "--options batch_size",
     "kalman"),
])
def test_sgd_flags_with_another_learner_are_refused_in_one_line(argv, flag, learner, capsys):
    """--lr / --batch-size are SGD's: with another learner they would change nothing, so they are refused,
    naming the flag, the learner it applies to and the learner flown (exit 2, before any flight)."""
    assert main(["fly", "--reference", "hover", "--duration", "0.1", *argv]) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    expected = f"almpc fly: error: {flag}: applies to the sgd learner only; the {learner} learner does not"
    assert err[0].startswith(expected)


def test_sgd_flags_reach_the_sgd_learner_and_the_defaults_are_the_setups():
    from almpc.cli.flight_args import setup_from_args
    from almpc.flight import FlightSetup

    setup = setup_from_args(_flight_args("--learner", "sgd", "--lr", "1e-3", "--batch-size", "5"))
    options = setup.active_learning_options()
    assert (options.learner, options.lr, options.batch_size) == ("sgd", 1e-3, 5)
    via_options = setup_from_args(_flight_args("--options", '{"learner": "sgd"}', "--lr", "1e-3"))
    assert via_options.active_learning_options().lr == 1e-3
    assert setup_from_args(_flight_args()).as_dict() == FlightSetup().as_dict()  # kalman, lr/B untouched
    assert setup_from_args(_flight_args("--learner", "sgd")).as_dict() == FlightSetup(learner="sgd").as_dict()


@pytest.mark.slow
def test_plant_rotorpy_flies_a_learned_controller_on_collective_thrust_and_body_rates(capsys):
    """``--plant rotorpy``: RotorPy's multirotor takes the learned controllers' collective thrust +
    body rates (tracked by the onboard rate loop) and flies the same flight as almpc's simulator."""
    pytest.importorskip("rotorpy")
    from almpc.flight import FlightSetup, build

    assert build(FlightSetup("static", plant="rotorpy")).controller.options.command == "rates"
    argv = ["fly", "--controller", "static", "--reference", "circle", "--duration", "0.3", "--json"]
    assert main([*argv, "--plant", "rotorpy"]) == 0
    theirs = _json_line(capsys)
    assert theirs["plant"] == "rotorpy" and theirs["completed"]
    assert theirs["counters"]["mpc_success"] == theirs["steps"] == 30
    assert main(argv) == 0
    ours = _json_line(capsys)
    for key in ("position_rmse_m", "max_position_error_m"):  # measured: equal to ~1e-9 m
        assert theirs[key] == pytest.approx(ours[key], rel=0, abs=1e-6)
