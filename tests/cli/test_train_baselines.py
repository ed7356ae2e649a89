"""``almpc train --kind residual_physics|lstm`` and ``almpc evaluate-prediction`` with them, end to end."""

import json

import pytest

from almpc.cli import main
from almpc.cli import train as train_cli
from almpc.learning import offline
from almpc.models.files import load_model, read_header

pytestmark = pytest.mark.usefixtures("restore_torch_threads")


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(n_flights=3, duration=2.0)


def test_kinds_match_the_trainer():
    assert train_cli.KINDS == offline.KINDS


def test_train_and_evaluate_the_baselines(dataset, tmp_path, capsys):
    files = {}
    for kind, extra in (("residual_physics", ["--hidden", "8"]),
                        ("lstm", ["--hidden", "8", "--history", "3", "--rollout-steps", "4"])):
        files[kind] = tmp_path / f"{kind}.npz"
        assert main(["train", "--data", str(dataset), "--kind", kind, "--out", str(files[kind]),
                     "--epochs", "2", "--val-fraction", "0.34", "--no-progress", "--json", *extra]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["kind"] == kind and summary["epochs_run"] == 2
        header = read_header(files[kind])
        assert header["kind"] == kind and header["provenance"]["config"]["kind"] == kind
        assert len(header["provenance"]["data"]["sha256"]) == 64
        assert type(load_model(files[kind], kind=kind)).__name__ in ("ResidualPhysicsMLP", "LSTMDynamics")
    assert read_header(files["lstm"])["architecture"]["history"] == 3
    assert read_header(files["lstm"])["provenance"]["config"]["rollout_steps"] == 4
    models = ",".join(f"{k}={p}" for k, p in files.items())
    out = tmp_path / "eval"
    assert main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset), "--models", models,
                 "--metric", "both", "--horizons", "0.1,0.5", "--json", "--quiet", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    for kind in files:
        assert result["model_files"][kind] == str(files[kind])
        assert result["models"][kind]["0.5"]["windows"] > 0  # pooled RMSE
        assert result["nanobench"]["models"][kind]["0.5"]["v_error_norm"] is not None  # NanoBench's metric
    assert "discrete" in result["missing"]  # not listed in --models


def test_refusals(dataset, tmp_path, capsys):
    assert main(["train", "--data", str(dataset), "--kind", "lstm", "--out", str(tmp_path / "a.npz"),
                 "--onnx", str(tmp_path / "a.onnx")]) == 2
    assert "--onnx: exports the discrete and continuous models only" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--kind", "residual_physics",
                 "--out", str(tmp_path / "b.npz"), "--position-update", "trapezoid"]) == 2
    assert "--position-update: only the discrete model has one" in capsys.readouterr().err
    assert main(["evaluate-prediction", "--vehicle", "paper250", "--data", str(dataset),
                 "--models", "gru=x.npz"]) == 2
    assert "--models: expected KIND=FILE" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing written
