"""``almpc evaluate-prediction`` end to end on a synthetic Parquet dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.cli import main
from almpc.data.flightlog import write_dataset
from almpc.models.files import save_model

from ..paths import NANOBENCH
from .synthetic import DT, physics_flight
from .test_predictors import random_mlp


@pytest.fixture
def dataset(tmp_path, rng):
    flights = [physics_flight(rng, T=160, name=f"f{i}") for i in range(2)]
    flights[1].meta["reference"] = "other"
    return write_dataset(tmp_path / "sim.parquet", flights, dt=DT, seed=0, command="test")


@pytest.fixture
def discrete_file(tmp_path, rng):
    model = random_mlp(rng)
    model = type(model)(model.weights, model.biases, model.input_mean, model.input_std, model.output_mean,
                        model.output_std, dt=DT, vehicle="paper250")
    return save_model(model, tmp_path / "d.npz")


def test_json_has_the_contract_keys_and_physics_is_exact(dataset, discrete_file, capsys):
    rc = main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--json", "--quiet",
               "--models", f"discrete={discrete_file}", "--horizons", "0.01,0.1,0.5,1.0"])
    out, err = capsys.readouterr()
    assert rc == 0
    result = json.loads(out)  # exactly one JSON object on stdout
    assert set(result["models"]) == {"discrete", "physics", "constant_velocity"}
    assert "continuous" in result["missing"] and "not given" in result["missing"]["continuous"]
    assert "continuous model missing" in err
    assert result["horizons"] == ["0.01", "0.1", "0.5", "1.0"]
    for model in result["models"].values():
        assert set(model) == {"0.01", "0.1", "0.5", "1.0"}
        for h in model.values():
            assert {"v_rmse", "w_rmse", "v_rmse_mean", "v_rmse_std", "windows"} <= set(h)
    phys = result["models"]["physics"]
    assert phys["1.0"]["v_rmse"] < 1e-9 and phys["1.0"]["w_rmse"] < 1e-9
    cv = result["models"]["constant_velocity"]
    assert cv["1.0"]["v_rmse"] > cv["0.1"]["v_rmse"] > 0  # errors grow with the horizon
    # 1.6 s flights, stride 0.1 s: windows with k + 100 <= 159 -> k = 0, 10, .., 50 -> 6 per flight
    assert phys["1.0"]["windows"] == 12 and phys["0.01"]["windows"] == 32
    assert [f["name"] for f in result["per_flight"]] == ["f0", "f1"]
    assert set(result["per_group"]) == {"synthetic", "other"}
    assert result["model_files"]["discrete"] == str(discrete_file)


def test_groups_filter_and_text_table(dataset, discrete_file, capsys):
    rc = main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--quiet",
               "--models", f"discrete={discrete_file}", "--groups", "other", "--horizons", "0.1"])
    out, _ = capsys.readouterr()
    assert rc == 0
    assert "other" in out and "synthetic" not in out and "pooled RMSE" in out


def test_wrong_vehicle_model_is_reported_missing_and_nothing_is_hidden(dataset, tmp_path, rng, capsys):
    cf_model = random_mlp(rng)
    cf_model = type(cf_model)(cf_model.weights, cf_model.biases, cf_model.input_mean, cf_model.input_std,
                              cf_model.output_mean, cf_model.output_std, dt=DT, vehicle="crazyflie")
    path = save_model(cf_model, tmp_path / "cf.npz")
    rc = main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--json", "--quiet",
               "--models", f"discrete={path}"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 0 and "discrete" not in result["models"] and "crazyflie" in result["missing"]["discrete"]


def test_bad_arguments_exit_2(dataset, capsys):
    assert main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset),
                 "--horizons", "0.1,-1"]) == 2
    assert main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset),
                 "--models", "dicsrete=x.npz"]) == 2
    assert main(["evaluate-prediction", "--vehicle", "nope", "--data", str(dataset)]) == 2
    assert "error" in capsys.readouterr().err
    # the arguments are checked before the data is read (a missing data path would be named otherwise)
    for flag, value in (("--models", "discrete"), ("--horizons", "0.1,-1")):
        argv = ["evaluate-prediction", "--vehicle", "crazyflie", "--data", "/no/such/dir", flag, value]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{flag}: expected" in err[0]


def test_plot_writes_pngs(dataset, discrete_file, tmp_path, capsys):
    out_dir = tmp_path / "out"
    rc = main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--quiet",
               "--models", f"discrete={discrete_file}", "--horizons", "0.5", "--out", str(out_dir), "--plot"])
    assert rc == 0
    pngs = sorted(out_dir.glob("rollout_*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 10_000 for p in pngs)
    saved = json.loads((out_dir / "result.json").read_text())
    assert np.isclose(saved["models"]["physics"]["0.5"]["v_rmse"], 0.0, atol=1e-9)
    assert "pooled RMSE" in (out_dir / "table.md").read_text()


def test_nothing_evaluable_exits_1(dataset, discrete_file, capsys):
    # 1.6 s flights cannot hold a 5 s window: every model is reported missing, exit code 1
    rc = main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--json", "--quiet",
               "--models", f"discrete={discrete_file}", "--horizons", "5.0"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 1 and result["models"] == {} and set(result["missing"]) >= {"physics", "constant_velocity"}




@pytest.mark.skipif(not NANOBENCH.is_dir(), reason="NanoBench sample not available")
def test_nanobench_directory_json(tmp_path, capsys):
    import shutil

    for stem in ("B2_circle_fast_rep1", "B6_linear_ramp_rep1"):
        for suffix in (".csv", "_metadata.yaml"):
            src = NANOBENCH / f"{stem}{suffix}"
            if src.is_file():
                shutil.copy(src, tmp_path / src.name)
    rc = main(["evaluate-prediction", "--vehicle", "crazyflie", "--data", str(tmp_path), "--json", "--quiet",
               "--models", "discrete=/nonexistent.npz", "--horizons", "0.1,0.5"])
    result = json.loads(capsys.readouterr().out)
    assert rc == 0 and result["data_source"] == "nanobench"
    # the shipped identified parameters are loaded by default for the Crazyflie
    assert set(result["models"]) == {"physics", "physics_identified", "constant_velocity"}
    assert result["model_files"]["physics_identified"].endswith("crazyflie_physics_identified.json")
    assert {g for g in result["per_group"]} == {"circle", "linear_ramp"}
    assert result["cleaning_report"]["files"], "the loader's cleaning report goes alongside"
    # Förster's PWM map over-predicts this vehicle's thrust: physics is worse than holding v
    cv, phys = result["models"]["constant_velocity"]["0.5"], result["models"]["physics"]["0.5"]
    assert phys["v_rmse"] > cv["v_rmse"] > 0
    ident = result["models"]["physics_identified"]["0.5"]  # identification removes most of that error
    assert ident["v_rmse"] < 0.3 * phys["v_rmse"] and ident["w_rmse"] < 0.3 * phys["w_rmse"]
