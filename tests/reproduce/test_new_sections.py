"""The sections beyond the eight paper experiments, at tiny sizes: Table IV on real flights (a few
truncated NanoBench files), Table VI, faults, soak, the model-learning study; and --summary-md."""

from __future__ import annotations

import json
import math
import sys
import types

import numpy as np
import pytest

from almpc.reproduce.engine import Engine, SerialExecutor


def _run(tmp_path, name, settings):
    from almpc.reproduce import reproduce

    done = reproduce(tmp_path, only=(name,), workers=1, settings=settings, progress=False, command="t")
    result = done["results"][name]
    assert not result.failures and not done["failures"], (result.failures, done["failures"])
    return done, result


def _report_draws(tmp_path, result, figures: int, text: str = "") -> str:
    """The section's report part: every figure drawn (none failed), its extra text present."""
    from almpc.reproduce.report import environment, write_report

    env = environment("serial (this process)", 1.0, {"cached": 0, "new": 1, "failed": 0})
    index, md = write_report(tmp_path / "report", {result.name: result}, env, [], "t")
    html = index.read_text()
    assert "figure failed" not in html and "extra table failed" not in html
    assert html.count("data:image/png;base64,") == figures
    assert text in html and text in md.read_text()
    return html


def test_table_iv_real_equals_almpc_evaluate_prediction(tiny_nanobench, tmp_path, capsys):
    """The section's numbers are those of `almpc evaluate-prediction --json` on the same flights
    (to 1e-12), for the three models, per family and pooled; the rollout figure's windows start on
    the logged state and their first step is the model's own step."""
    from almpc.cli import main

    params = {"data": str(tiny_nanobench), "horizons": (0.1, 0.5)}
    done, result = _run(tmp_path / "r", "table_iv_real", {"params": params})
    assert done["counts"] == {"cached": 0, "new": 1, "failed": 0}
    assert (
        main(
            [
                "evaluate-prediction",
                "--vehicle",
                "crazyflie",
                "--data",
                str(tiny_nanobench),
                "--horizons",
                "0.1,0.5",
                "--physics-identified",
                "none",
                "--json",
                "--quiet",
            ]
        )
        == 0
    )
    cli = json.loads(capsys.readouterr().out)
    rows = {(r["reference"], r["variant"]): r for r in result.rows}
    assert {g for g, _ in rows} == {"circle", "oval", "figure_eight", "pooled"}
    for (group, model), row in rows.items():
        ref = cli["models"][model] if group == "pooled" else cli["per_group"][group][model]
        for h in ("0.1", "0.5"):
            for q in ("v", "w"):
                assert math.isclose(row[f"{q}_rmse_{h}s"], ref[h][f"{q}_rmse"], rel_tol=1e-12), (group, model)
    data = result.flights[0][0]["result"]["rollout"]
    from almpc.evaluation.data import load_evaluation_data
    from almpc.reproduce.real_flights import predictors
    from almpc.systems.vehicles import get_vehicle

    flight = load_evaluation_data(tiny_nanobench, "crazyflie").flights[0]
    assert data["flight"] == flight.name
    model = predictors(get_vehicle("crazyflie"))["discrete"]
    first = data["models"]["discrete"][0]
    k = int(round(first["t"][0] / flight.dt))
    assert np.allclose(first["v"][0], flight.x[k, 3:6], atol=1e-12)
    x1 = model.step(flight.x[k][None], model.inputs(flight)[k][None])[0]
    assert np.allclose(first["v"][1], x1[3:6], atol=1e-9) and np.allclose(first["w"][1], x1[10:13], atol=1e-9)
    html = _report_draws(tmp_path, result, 2, "Table IV (its quadrotor")
    assert "discrete below continuous-time, v and w RMSE per trajectory at 0.1 s" in html


def test_table_iv_real_claims_count_cells_and_the_best_improvement():
    from almpc.reproduce.extra_report import claims_real

    rows = [
        {"reference": g, "variant": m, "v_rmse_0.1s": v, "w_rmse_0.1s": w}
        for g, m, v, w in (
            ("a", "discrete", 1.0, 1.0),
            ("a", "continuous", 2.0, 1.1),
            ("b", "discrete", 1.0, 1.0),
            ("b", "continuous", 0.9, 1.25),
            ("pooled", "discrete", 1.0, 1.0),
            ("pooled", "physics", 2.0, 0.5),
        )
    ]
    claims = {c.claim: c for c in claims_real(rows, [rows])}
    cells = claims["discrete below continuous-time, v and w RMSE per trajectory at 0.1 s (real flights)"]
    assert cells.ours == "3 of 4 cells" and cells.verdict == "different"  # 75 % < 11/12
    best = claims["discrete vs continuous-time: best improvement at 0.1 s (up to)"]
    assert best.ours == "-50 % (v, a)" and best.verdict == "met"  # a: 1/2 - 1; paper -54 %
    assert claims["learned discrete below nominal physics, pooled v RMSE at 0.1 s"].verdict == "met"
    assert claims["learned discrete below nominal physics, pooled w RMSE at 0.1 s"].verdict == "not met"


def _bench(hidden):
    """A stand-in for bench_architecture's result (the benchmark itself has its own tests; the real
    one compiles for a minute per architecture on a loaded machine): times from the sizes."""
    ms = lambda v: {"median_ms": v, "p99_ms": 2 * v}  # noqa: E731
    n = sum(hidden) / 100
    return {
        "model": "hover-linear",
        "learners_finite": True,
        "model_prediction": ms(0.01 * n),
        "model_update_sgd_compiled": ms(0.02 * n),
        "adaptive_mpc": ms(0.5 * n),
        "adaptive_step_wall": ms(0.8 * n),
    }


def test_table_vi_rows_per_architecture_and_the_paper_form_by_name(tmp_path, monkeypatch):
    from almpc.reproduce import table_vi

    monkeypatch.setattr(table_vi, "time_architecture", lambda hidden, calls, warmup, seed: _bench(hidden))
    monkeypatch.setitem(sys.modules, "almpc.benchmarks.table_vi", None)  # a build without the paper form
    settings = {
        "seeds": 1,
        "params": {"calls": 3, "warmup": 1, "architectures": [[64, 64, 32], [256, 128, 128, 64]]},
    }
    done, result = _run(tmp_path / "a", "table_vi", settings)
    assert done["counts"] == {"cached": 0, "new": 3, "failed": 0}
    small, big = result.rows
    assert (small["variant"], big["variant"]) == ("64-64-32", "256-128-128-64")
    assert math.isclose(small["control_rate_hz"], 1000 / (0.8 * 1.6), rel_tol=1e-12)
    assert math.isclose(big["mpc_ms"], 0.5 * 5.76, rel_tol=1e-12)
    from almpc.reproduce.extra_report import claims_table_vi
    from almpc.reproduce.report import extra_markdown

    verdicts = [c.verdict for c in claims_table_vi(result.rows, result.per_seed)]
    assert verdicts == ["met", "met", "met"]  # grows, falls, 781 Hz >= 100 Hz
    assert "not available" in extra_markdown("table_vi", result)
    _report_draws(tmp_path, result, 1, "not available")
    fake = types.ModuleType("almpc.benchmarks.table_vi")
    fake.run_table_vi = lambda architectures, calls, warmup, seed: {
        "rows": [{"architecture": "-".join(map(str, a)), "mpc_ms": 1.5} for a in architectures]
    }
    monkeypatch.setitem(sys.modules, "almpc.benchmarks.table_vi", fake)
    assert table_vi.paper_form([[64, 64, 32]], 3, 1, 0) == {
        "available": True,
        "rows": [{"architecture": "64-64-32", "mpc_ms": 1.5}],
    }
    fake.run_table_vi = lambda **kw: 3.0
    assert table_vi.paper_form([[64, 64, 32]], 3, 1, 0)["available"] is False


@pytest.mark.slow
def test_table_vi_section_with_the_package_s_paper_form(tmp_path, monkeypatch):
    """The section calls almpc.benchmarks.table_vi.run_table_vi by name (here with a tiny training
    recipe): its rows are in the section's log and in the report's Table VI part, acados skipped."""
    from almpc.benchmarks import table_vi as paper
    from almpc.reproduce import table_vi
    from almpc.reproduce.report import extra_markdown

    monkeypatch.setenv("ALMPC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(paper, "QUICK_RECIPE", paper.TrainingRecipe(flights=2, flight_duration=1.0, epochs=1))
    monkeypatch.setattr(table_vi, "time_architecture", lambda hidden, calls, warmup, seed: _bench(hidden))
    settings = {"seeds": 1, "params": {"calls": 3, "warmup": 1, "architectures": [[8, 8]]}}
    done, result = _run(tmp_path / "a", "table_vi", settings)
    assert done["counts"] == {"cached": 0, "new": 2, "failed": 0}
    form = result.flights[0][0]["result"]["paper_form"]
    assert form["available"] and [r["architecture"] for r in form["rows"]] == ["64-32-32", "8-8"]
    assert form["rows"][0]["u0_max_abs_diff"] <= 1e-12 and form["rows"][0]["solves"] == 3
    text = extra_markdown("table_vi", result)
    assert "not available" not in text and "Paper-form Table VI benchmark" in text
    rows = [line for line in text.splitlines() if line.startswith(("| 64-32-32 |", "| 8-8 |"))]
    assert len(rows) == 2 and all("skipped (no acados Python" in line for line in rows)


def test_time_architecture_is_bench_control_s_measurement():
    """The worker function returns bench_architecture's keys the rows read (a short run: the
    shipped 64-32-32 model, 2 calls)."""
    from almpc.reproduce.table_vi import time_architecture

    t = time_architecture([64, 32, 32], calls=2, warmup=1, seed=0)
    assert t["model"] == "shipped"
    for key in ("model_prediction", "model_update_sgd_compiled", "adaptive_mpc", "adaptive_step_wall"):
        assert t[key]["median_ms"] > 0, key


def test_faults_section_rows_equal_almpc_experiment_faults(tmp_path):
    from almpc.experiments.paper import ExperimentConfig, run_experiment

    settings = {
        "duration": 5.6,
        "controllers": ("nominal",),
        "seeds": 1,
        "params": {"faults": ("nan_burst:t=5",), "references": ("hover",)},
    }
    done, result = _run(tmp_path / "r", "faults", settings)
    assert done["counts"]["new"] == 1
    run_experiment(
        "faults",
        ExperimentConfig(
            out=str(tmp_path / "e"),
            duration=5.6,
            controllers=("nominal",),
            seeds=1,
            params={"faults": ["nan_burst:t=5"], "references": ["hover"]},
        ),
    )
    expected = json.loads((tmp_path / "e" / "faults.json").read_text())["per_seed"]
    strip = [[{k: v for k, v in r.items() if k != "step_ms_median"} for r in rows] for rows in expected]
    ours = json.loads(
        json.dumps(
            [
                [{k: v for k, v in r.items() if k != "step_ms_median"} for r in rows]
                for rows in result.per_seed
            ]
        )
    )
    assert ours == strip
    assert "almpc experiment faults" in result.command and "--faults nan_burst:t=5" in result.command
    _report_draws(tmp_path, result, 1, "every controller flies through the estimate faults")


def test_soak_section_is_run_soak_flown_on_a_worker(tmp_path):
    """The rows are run_soak's (the same flight: RMSE and counters equal; the timing and memory
    columns are measurements of the process that flies)."""
    from almpc.experiments.paper import ExperimentConfig
    from almpc.experiments.soak import run_soak

    params = {"minutes": 0.05, "minute_s": 1.5, "fault_every": 2.0}
    done, result = _run(tmp_path / "r", "soak", {"params": params, "seeds": 1})
    theirs = run_soak(
        ExperimentConfig(out=str(tmp_path / "e"), seed=0),
        minutes=0.05,
        fault_every=2.0,
        plot=False,
        minute_s=1.5,
    )
    measured = ("step_ms_median", "step_ms_p99", "step_cpu_ms_median", "step_cpu_ms_p99", "rss_mb")
    assert [{k: v for k, v in r.items() if k not in measured} for r in result.per_seed[0]] == json.loads(
        json.dumps([{k: v for k, v in r.items() if k not in measured} for r in theirs])
    )
    assert len(result.rows) == 2
    _report_draws(tmp_path, result, 1, "seed 0: learner finite throughout")


def test_study_fold_equals_the_study_driver(tiny_nanobench, tmp_path):
    """One fold through the section (a Ray-able call task) gives the errors of the study's own
    driver (run_study) with the same budget: the same training, bit for bit."""
    from almpc.data.sources import load_flights
    from almpc.experiments.studies.losses_and_data_size import StudyBudget, loss_variants, run_study

    params = {
        "data": str(tiny_nanobench),
        "families": ("oval",),
        "variants": ("cauchy_c1",),
        "epochs": 1,
        "patience": 0,
    }
    done, result = _run(tmp_path / "r", "study", {"params": params, "seeds": 1})
    (row,) = result.rows
    import torch

    flights, _ = load_flights(tiny_nanobench, "crazyflie")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the study's command line (and the section's worker)
    theirs = run_study(
        flights,
        {"cauchy_c1": loss_variants()["cauchy_c1"]},
        ["oval"],
        StudyBudget(epochs=1, patience=0, seed=0),
        vehicle="crazyflie",
        out=tmp_path / "study.json",
        log=lambda s: None,
    )
    torch.set_num_threads(threads)
    for h in ("0.1", "0.5"):
        assert row[f"v_rmse_{h}s"] == theirs[0]["errors"][h]["v_rmse"]
        assert row[f"w_rmse_{h}s"] == theirs[0]["errors"][h]["w_rmse"]
    _report_draws(tmp_path, result, 1)


def test_summary_md_lists_every_claim_of_the_run(tiny_run, capsys):
    from almpc.cli import main

    out, _ = tiny_run
    summary = json.loads((out / "summary.json").read_text())
    assert main(["reproduce", "--out", str(out), "--summary-md"]) == 0
    text = capsys.readouterr().out
    assert summary["claims"] and text.count("\n| mixed_props |") == len(summary["claims"])
    for c in summary["claims"]:
        assert f"| {c['claim']} | {c['paper']} | {c['ours']} | {c['verdict']} |" in text
    tasks = summary["environment"]["tasks"]
    assert f"{len(summary['claims'])} claims:" in text
    assert f"tasks {tasks['cached']} cached, {tasks['new']} new, 0 failed" in text
    assert main(["reproduce", "--out", str(out / "nowhere"), "--summary-md"]) == 2


def test_engine_call_files_enter_the_hash(tmp_path):
    """A data file a call reads is part of its hash: changed bytes, a new task."""
    data = tmp_path / "d.csv"
    data.write_text("1\n")
    engine = Engine(tmp_path, SerialExecutor(), progress=False)
    engine.call("json:loads", {"s": "1"}, files=(data,))
    engine.call("json:loads", {"s": "1"}, files=(data,))
    data.write_text("2\n")
    engine.call("json:loads", {"s": "1"}, files=(data,))
    assert engine.counts == {"cached": 1, "new": 2, "failed": 0}
