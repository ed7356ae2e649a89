"""``almpc train`` end to end on a small synthetic Parquet dataset."""

import json

import numpy as np
import pytest

from almpc.cli import main
from almpc.data.flightlog import write_dataset
from almpc.learning.provenance import content_hash
from almpc.learning.synthetic import synthetic_flights
from almpc.models.files import load_model, read_header
from almpc.systems.vehicles import PAPER_QUADROTOR

pytestmark = pytest.mark.usefixtures("restore_torch_threads")


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(n_flights=4, duration=3.0)


def test_train_writes_a_model_with_provenance(dataset, tmp_path, capsys):
    out = tmp_path / "model.npz"
    code = main(["train", "--data", str(dataset), "--vehicle", "paper250", "--out", str(out), "--epochs", "3",
                 "--hidden", "16,16", "--dt", "0.02", "--seed", "5", "--val-fraction", "0.25",
                 "--onnx", str(tmp_path / "model.onnx"), "--json", "--no-progress"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["epochs_run"] == 3 and summary["train_flights"] == 3 and summary["val_flights"] == 1
    model = load_model(out, vehicle="paper250", dt=0.02, input_kind="thrust", kind="discrete")
    assert model.hidden_sizes == (16, 16) and model.residual
    prov = read_header(out)["provenance"]
    assert prov["data"]["sha256"] == content_hash(dataset)
    assert prov["seed"] == 5 and prov["config"]["dt"] == 0.02
    assert "torch" in prov["versions"] and prov["metrics"]["epochs_run"] == 3
    assert (tmp_path / "model.onnx").is_file()
    assert not (tmp_path / "model.npz.ckpt").exists(), "a finished run removes its checkpoint"
    assert len(prov["config"]["data_sha256"]) == 64
    cleaning = prov["cleaning"]
    assert cleaning["rows_read"] == cleaning["rows_kept"] == 4 * 301 and cleaning["rows_dropped"] == {}
    assert summary["cleaning"]["files_dropped"] == []


def test_train_continuous_baseline(dataset, tmp_path):
    out = tmp_path / "cont.npz"
    assert main(["train", "--data", str(dataset), "--kind", "continuous", "--out", str(out), "--epochs", "2",
                 "--hidden", "8", "--no-progress"]) == 0
    assert type(load_model(out, kind="continuous")).__name__ == "ContinuousTimeMLP"


def test_train_refuses_bad_input(dataset, tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(dataset), "--vehicle", "crazyflie", "--out", str(out),
                 "--epochs", "1"]) == 2
    assert "vehicle" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--out", str(out), "--dt", "0.015", "--epochs", "1"]) == 2
    assert "dt" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "missing.parquet"), "--out", str(out)]) == 2
    with pytest.raises(SystemExit):
        main(["train", "--data", str(dataset), "--out", str(out), "--hidden", "a,b"])
    assert not out.exists()


def test_position_update_choices_match_the_model():
    from almpc.cli.train import POSITION_UPDATES as CLI_CHOICES
    from almpc.models.mlp import POSITION_UPDATES

    assert CLI_CHOICES == POSITION_UPDATES


def test_train_position_update_sets_only_the_header(dataset, tmp_path):
    """Same seed, euler vs trapezoid: identical weights (position is not in the loss), different rule."""
    models = {}
    for rule in ("euler", "trapezoid"):
        out = tmp_path / f"{rule}.npz"
        assert main(["train", "--data", str(dataset), "--out", str(out), "--epochs", "2", "--hidden", "8",
                     "--dt", "0.02", "--seed", "3", "--position-update", rule, "--no-progress"]) == 0
        models[rule] = load_model(out, kind="discrete")
        assert read_header(out)["provenance"]["config"]["position_update"] == rule
    euler, trapezoid = models["euler"], models["trapezoid"]
    assert euler.position_update == "euler" and trapezoid.position_update == "trapezoid"
    for a, b in zip(euler.weights, trapezoid.weights, strict=True):
        np.testing.assert_array_equal(a, b)
    # The rule is used: position after one step differs by dt/2 (v' - v), velocity does not.
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(size=3), rng.normal(size=3), [1.0, 0.0, 0.0, 0.0],
                        0.1 * rng.normal(size=3)])
    u = np.full(4, PAPER_QUADROTOR.mass * 9.81 / 4)
    xe, xt = euler.step(x, u), trapezoid.step(x, u)
    np.testing.assert_allclose(xt[3:], xe[3:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(xt[:3] - xe[:3], 0.02 / 2 * (xe[3:6] - x[3:6]), rtol=0, atol=1e-12)


def test_train_continuous_refuses_trapezoid(dataset, tmp_path, capsys):
    out = tmp_path / "cont.npz"
    assert main(["train", "--data", str(dataset), "--kind", "continuous", "--out", str(out), "--epochs", "1",
                 "--position-update", "trapezoid", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--position-update" in err and "continuous" in err
    assert not out.exists()


# --- issue 9: guard rails of `almpc train` ---------------------------------------------------
TRAIN = ["--vehicle", "paper250", "--epochs", "5", "--hidden", "16,16", "--dt", "0.02", "--seed", "5",
         "--val-fraction", "0.25", "--checkpoint-every", "3", "--no-progress", "--json"]


def interrupt_at_epoch(monkeypatch, epoch):
    """Ctrl-C during ``epoch`` (after the checkpoint of epoch 3)."""
    from almpc.learning import offline

    real = offline._train_epoch

    def epoch_or_interrupt(*args, **kwargs):
        if kwargs["epoch"] == epoch:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(offline, "_train_epoch", epoch_or_interrupt)


def test_resume_continues_only_its_own_run(dataset, tmp_path, capsys, monkeypatch):
    full = tmp_path / "full.npz"
    assert main(["train", "--data", str(dataset), "--out", str(full), *TRAIN]) == 0
    out = tmp_path / "m.npz"
    ckpt = tmp_path / "m.npz.ckpt"
    with monkeypatch.context() as m:
        interrupt_at_epoch(m, 4)
        assert main(["train", "--data", str(dataset), "--out", str(out), *TRAIN]) == 130
    assert ckpt.is_file() and not out.exists()
    assert "interrupted, no model written; its checkpoint" in capsys.readouterr().err
    # another dataset, other settings, or a fresh start over the checkpoint: refused, naming what differs
    other = tmp_path / "other.parquet"
    other_flights = synthetic_flights(PAPER_QUADROTOR, np.random.default_rng(9), n_flights=4, duration=3.0,
                                      dt=0.01)
    write_dataset(other, other_flights, dt=0.01, seed=9, command="test")
    assert main(["train", "--data", str(other), "--out", str(out), *TRAIN, "--resume"]) == 2
    assert "data_sha256: checkpoint" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--out", str(out), *TRAIN, "--resume",
                 "--hidden", "8"]) == 2
    assert "config.hidden_sizes: checkpoint [16, 16], this run [8]" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--out", str(out), *TRAIN]) == 2
    assert "pass --resume to continue it or --force" in capsys.readouterr().err
    assert ckpt.is_file() and not out.exists()
    # its own run: resumed to the end, the same weights as the uninterrupted run, checkpoint removed
    assert main(["train", "--data", str(dataset), "--out", str(out), *TRAIN, "--resume"]) == 0
    a, b = load_model(full), load_model(out)
    for wa, wb in zip(a.weights + a.biases, b.weights + b.biases, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert not ckpt.exists()
    assert main(["train", "--data", str(dataset), "--out", str(tmp_path / "n.npz"), *TRAIN, "--resume"]) == 2
    assert "--resume: no checkpoint" in capsys.readouterr().err


def test_out_is_checked_before_any_work(dataset, tmp_path, capsys):
    missing_data = str(tmp_path / "missing.parquet")  # would fail at loading: --out must fail first
    assert main(["train", "--data", missing_data, "--out", str(tmp_path), "--epochs", "1"]) == 2
    assert "--out: expected a file path, got the directory" in capsys.readouterr().err
    existing = tmp_path / "model.npz"
    existing.write_bytes(b"an earlier model")
    assert main(["train", "--data", missing_data, "--out", str(existing), "--epochs", "1"]) == 2
    assert f"--out: {existing} exists; pass --force" in capsys.readouterr().err
    assert existing.read_bytes() == b"an earlier model"
    assert main(["train", "--data", missing_data, "--out", str(tmp_path / "new.npz"), "--onnx", str(tmp_path),
                 "--epochs", "1"]) == 2
    assert "--onnx: expected a file path" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--out", str(existing), "--epochs", "1", "--hidden", "8",
                 "--force", "--no-progress"]) == 0
    assert load_model(existing).hidden_sizes == (8,)


def test_a_non_finite_loss_exits_1_naming_the_epoch_and_writes_no_model(dataset, tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(dataset), "--out", str(out), "--epochs", "3", "--hidden", "8",
                 "--lr", "1e20", "--batch-size", "64", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "loss inf at epoch 1 (batch" in err or "loss nan at epoch 1 (batch" in err
    assert "no model written" in err and not out.exists()


@pytest.fixture
def nanobench_dir(tmp_path):
    from tests.data.synthetic_nanobench import make_columns, write_csv

    d = tmp_path / "nb"
    d.mkdir()
    for k in range(3):
        cols, _ = make_columns(n=400, ground_rows=20, seed=k)
        write_csv(d / f"B1_hover_rep{k + 1}.csv", cols)
    raw = (d / "B1_hover_rep3.csv").read_bytes()
    (d / "B1_hover_rep3.csv").write_bytes(raw[:-20])  # cut off mid-line
    cols, _ = make_columns(n=400, seed=7)
    cols["vel_x"] = cols.pop("vx")
    write_csv(d / "B1_hover_rep4.csv", cols)
    return d


def test_pwm_data_is_refused_for_a_thrust_vehicle_naming_both(nanobench_dir, tmp_path, capsys):
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "paper250", "--out", str(out),
                 "--epochs", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "'pwm' inputs" in err and "vehicle 'paper250' takes 'thrust' inputs" in err
    assert not out.exists()


def test_the_cleaning_report_is_printed_and_stored(nanobench_dir, tmp_path, capsys):
    out = tmp_path / "cf.npz"
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "crazyflie", "--out", str(out),
                 "--epochs", "1", "--hidden", "8", "--val-fraction", "0", "--no-progress", "--json"]) == 0
    captured = capsys.readouterr()
    assert "3 of 4 files used" in captured.err
    assert "dropped 1 rows: truncated_last_line" in captured.err
    assert "dropped file B1_hover_rep4: missing_columns: required columns ['vx'] missing" in captured.err
    cleaning = read_header(out)["provenance"]["cleaning"]
    assert cleaning["format"] == "nanobench" and cleaning["files_read"] == 4
    assert cleaning["rows_dropped"]["truncated_last_line"] == 1 and cleaning["rows_dropped"]["ground"] == 60
    assert cleaning["files_dropped"] == [{"file": "B1_hover_rep4", "status": "missing_columns",
                                          "reason": cleaning["files_dropped"][0]["reason"]}]
    assert json.loads(captured.out.strip().splitlines()[-1])["cleaning"] == {
        k: cleaning[k] for k in ("files_read", "files_dropped", "rows_read", "rows_kept", "rows_dropped")}
    assert load_model(out, vehicle="crazyflie", input_kind="pwm").input_kind == "pwm"


def test_parquet_rows_that_are_not_finite_are_dropped_and_reported(tmp_path, capsys):
    flights = synthetic_flights(PAPER_QUADROTOR, np.random.default_rng(0), n_flights=2, duration=3.0, dt=0.01)
    flights[0].x[100, 4] = np.nan
    flights[1].u[7] = np.inf
    path = tmp_path / "nan.parquet"
    write_dataset(path, flights, dt=0.01, seed=0, command="test")
    out = tmp_path / "m.npz"
    assert main(["train", "--data", str(path), "--out", str(out), "--epochs", "1", "--hidden", "8",
                 "--val-fraction", "0", "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "rows kept 600 of 602" in captured.err  # 2 flights of 301 samples
    assert "no validation flights" in captured.out and "nan" not in captured.out  # --val-fraction 0
    assert read_header(out)["provenance"]["cleaning"]["rows_dropped"] == {"non_finite": 2}


def test_input_map_trains_a_thrust_model_on_pwm_logs_and_stores_the_map(nanobench_dir, tmp_path, capsys):
    from almpc.learning.identification import load_identified
    from almpc.models import SHIPPED_DIR

    out = tmp_path / "cf_thrust.npz"
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "crazyflie", "--out", str(out),
                 "--epochs", "1", "--hidden", "8", "--val-fraction", "0", "--no-progress",
                 "--input-map", "identified"]) == 0
    header = read_header(out)
    expected = load_identified(SHIPPED_DIR / "crazyflie_physics_identified.json").input_map(
        source="shipped crazyflie_physics_identified.json (almpc identify)").to_dict()
    assert header["input_kind"] == "thrust" and header["input_map"] == expected
    assert header["provenance"]["config"]["input_map"] == expected
    model = load_model(out, vehicle="crazyflie", input_kind="thrust")
    assert not model.input_map.motor_state
    motor = tmp_path / "cf_motor.npz"
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "crazyflie", "--out", str(motor),
                 "--epochs", "1", "--hidden", "8", "--val-fraction", "0", "--no-progress",
                 "--input-map", "identified", "--motor-state"]) == 0
    params = load_identified(SHIPPED_DIR / "crazyflie_physics_identified.json").parameters
    assert load_model(motor).input_map.delay_s == params.input_delay_s > 0  # the motor-state estimate
    capsys.readouterr()
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "crazyflie", "--out",
                 str(tmp_path / "x.npz"), "--epochs", "1", "--motor-state", "--no-progress"]) == 2
    assert "--motor-state: needs --input-map" in capsys.readouterr().err


def test_input_map_refuses_thrust_data(dataset, tmp_path, capsys):
    assert main(["train", "--data", str(dataset), "--out", str(tmp_path / "m.npz"), "--epochs", "1",
                 "--input-map", "identified", "--no-progress"]) == 2
    assert "--input-map: maps PWM logs to thrusts; the data logs 'thrust' inputs" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["continuous", "residual_physics", "lstm"])
def test_every_kind_takes_the_input_map_and_is_evaluated_on_the_mapped_thrusts(nanobench_dir, tmp_path, kind):
    from almpc.data.sources import load_flights
    from almpc.evaluation.prediction import (
        ContinuousModelPredictor,
        DiscreteModelPredictor,
        HistoryModelPredictor,
    )

    out = tmp_path / f"{kind}.npz"
    extra = ["--history", "3", "--rollout-steps", "5"] if kind == "lstm" else []
    assert main(["train", "--data", str(nanobench_dir), "--vehicle", "crazyflie", "--kind", kind, "--out",
                 str(out), "--epochs", "1", "--hidden", "8", "--val-fraction", "0", "--no-progress",
                 "--input-map", "identified", *extra]) == 0
    model = load_model(out, kind=kind)
    assert model.input_kind == "thrust" and model.input_map is not None
    flight = load_flights(nanobench_dir, "crazyflie")[0][0]
    adapters = {"continuous": ContinuousModelPredictor, "lstm": HistoryModelPredictor}
    adapter = adapters.get(kind, DiscreteModelPredictor)
    got = adapter(model).inputs(flight)
    np.testing.assert_array_equal(got, model.input_map.thrusts(flight))
