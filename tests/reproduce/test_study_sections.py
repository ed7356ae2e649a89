"""The beyond-the-paper study sections `study_heading` (``almpc study lofo``, world vs heading frame)
and `study_output_form` (``almpc study output_form``): their task lists in quick and full mode, the
claims' verdict rules on synthetic rows, and rows equal to the study command's on tiny data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from almpc.reproduce import extra_report as X
from almpc.reproduce.own import output_form_row
from almpc.reproduce.sections import section_config

from .conftest import NANOBENCH
from .test_new_sections import _report_draws, _run


class RecordingEngine:
    """Stands in for the Engine: records every call task, answers it with ``answer(kwargs)``."""

    def __init__(self, answer):
        self.calls, self.answer, self.cpu = [], answer, 0.0

    def add_cpu(self, cpu):
        self.cpu += cpu

    def call(self, function, kwargs, files=(), label="", local=False):
        self.calls.append({"function": function, "kwargs": kwargs, "files": tuple(files), "label": label})
        return self.answer(kwargs)

    def map_threads(self, fn, items):
        return [fn(i) for i in items]


def _heading_answer(kwargs):
    e = {"v_rmse": 0.1, "w_rmse": 0.2, "windows": 5, "diverged": 0}
    return {"family": kwargs["family"], "frame": kwargs["frame"], "flights": 2, "fold_s": 1.0,
            "subprocess_cpu_s": 2.0,
            "train": {"epochs_run": 3, "best_epoch": 3, "train_flights": 8, "val_flights": 2},
            "models": {m: {str(h): e for h in kwargs["budget"]["horizons"]}
                       for m in ("discrete", "constant_velocity", "physics")}}


def _needs_nanobench():
    if not NANOBENCH.is_dir():
        pytest.skip(f"no NanoBench flights at {NANOBENCH}")


@pytest.mark.parametrize("quick", [True, False])
def test_study_heading_tasks_quick_and_full(quick, tmp_path):
    """Quick: circle and trefoil held out, 2 CSVs a family, 3 epochs, 0.1 / 0.5 s; full: all six
    families, every CSV, docs/beyond_paper.md's budget (300 epochs, patience 30, Cauchy c = 1,
    dt 0.01 s), 0.1 / 0.5 / 1.0 s, seed 0 only. One task per (family, frame); its hash holds the
    CSV and metadata bytes."""
    from almpc.evaluation.lofo import families_in
    from almpc.reproduce.own import run_heading_section
    from almpc.reproduce.sections import experiment_command

    _needs_nanobench()
    cfg = section_config("study_heading", tmp_path, quick=quick)
    assert cfg.seeds == 1
    engine = RecordingEngine(_heading_answer)
    rows = run_heading_section(cfg, engine, [])
    fams = ["circle", "trefoil"] if quick else sorted(families_in(NANOBENCH))
    assert len(fams) == 6 or quick
    assert [(c["kwargs"]["family"], c["kwargs"]["frame"]) for c in engine.calls] == [
        (f, frame) for f in fams for frame in ("world", "heading")]
    assert {c["function"] for c in engine.calls} == {"almpc.reproduce.own:heading_fold"}
    assert engine.cpu == 2.0 * len(engine.calls)  # the folds' subprocesses, counted for the section
    budget = engine.calls[0]["kwargs"]["budget"]
    assert budget == {"epochs": 3 if quick else 300, "patience": 0 if quick else 30, "seed": 0, "dt": 0.01,
                      "loss": "cauchy", "loss_scale": 1.0,
                      "horizons": [0.1, 0.5] if quick else [0.1, 0.5, 1.0]}
    files = engine.calls[0]["kwargs"]["files"]
    assert len(files) == (12 if quick else len(list(NANOBENCH.glob("*.csv"))))
    hashed = engine.calls[0]["files"]
    assert set(files) < set(hashed) and all(Path(f).is_file() for f in hashed)
    assert len(hashed) == 2 * len(files)  # every CSV has its metadata file
    assert [(r["reference"], r["variant"]) for r in rows] == [
        *((f, frame) for f in fams for frame in ("world", "heading")),
        *((f, "constant_velocity") for f in fams)]
    command = experiment_command("study_heading", cfg)
    assert command.count("almpc study lofo") == 2 and '--discrete-args "--frame heading"' in command
    assert ("--epochs 3 --patience 0" if quick else "--epochs 300 --patience 30") in command
    assert ("first 2 CSV" in command) == quick


@pytest.mark.parametrize("quick", [True, False])
def test_study_output_form_tasks_quick_and_full(quick, tmp_path):
    """Quick: 2 CSVs a family, 3 epochs, 1 seed; full: every CSV, docs/models.md's budget (100 epochs,
    patience 30), 3 seeds. One task per (variant, seed)."""
    from almpc.reproduce.own import run_output_form_section
    from almpc.reproduce.sections import experiment_command

    _needs_nanobench()
    cfg = section_config("study_output_form", tmp_path, quick=quick)
    assert cfg.seeds == (1 if quick else 3)

    def answer(kwargs):
        e = {"p_rmse": 0.1, "v_rmse": 0.2, "attitude_rmse_deg": 3.0, "windows": 9}
        return {"variant": kwargs["variant"], "dt": 0.01, "train_flights": 9, "val_flights": 3,
                "epochs_run": 3, "best_epoch": 2, "wall_s": 1.0,
                "one_step": {"v_rmse": 0.01, "w_rmse": 0.1, "attitude_rmse_deg": 0.2, "samples": 99},
                "rollout_0.1s": e, "rollout_0.5s": e}

    engine = RecordingEngine(answer)
    rows = run_output_form_section(cfg, engine, [])
    assert [c["kwargs"]["variant"] for c in engine.calls] == ["discrete_residual", "discrete_direct",
                                                              "continuous"]
    budget = {"epochs": 3 if quick else 100, "patience": 0 if quick else 30, "seed": 0, "dt": None}
    assert engine.calls[0]["kwargs"]["budget"] == budget
    assert len(engine.calls[0]["kwargs"]["files"]) == (12 if quick else len(list(NANOBENCH.glob("*.csv"))))
    assert [r["variant"] for r in rows] == ["discrete_residual", "discrete_direct", "continuous"]
    assert (rows[0]["v_rmse_0.5s"], rows[0]["att_deg_0.1s"], rows[0]["one_step_w_rmse"]) == (0.2, 3.0, 0.1)
    command = experiment_command("study_output_form", cfg)
    assert command.startswith("almpc study output_form --data ") and "--vehicle crazyflie" in command
    assert ("--epochs 3 --patience 0" if quick else "--epochs 100 --patience 30") in command


def _heading_rows(changes_v, changes_w, world=(0.1, 0.2)):
    """One seed's rows: per family heading = world * (1 + change) at 0.5 s."""
    rows = []
    for k, (cv, cw) in enumerate(zip(changes_v, changes_w, strict=True)):
        fam = f"f{k}"
        rows += [{"reference": fam, "variant": "world", "v_rmse_0.5s": world[0], "w_rmse_0.5s": world[1]},
                 {"reference": fam, "variant": "heading", "v_rmse_0.5s": world[0] * (1 + cv),
                  "w_rmse_0.5s": world[1] * (1 + cw)},
                 {"reference": fam, "variant": "constant_velocity", "v_rmse_0.5s": 9.0, "w_rmse_0.5s": 9.0}]
    return rows


def test_heading_claims_count_ties_and_the_change_of_the_mean():
    """v: every family ties or better (+1.9 % is a tie) -> met; mean change (-10 + 1.9 - 2)/3 = -3.4 %
    vs the docs' -6.2 %: sign, more than half -> met. w: 2 of 3 tie -> different (>= 2/3); its mean
    +1 % has the other sign of -1.3 % -> not met. A second seed with one v loss: 5/6 -> different."""
    seed0 = _heading_rows([-0.10, 0.019, -0.02], [0.0, 0.05, -0.02])
    claims = {c.claim: c for c in X.claims_heading(seed0, [seed0])}
    v = claims["heading beats or ties (within 2 %) world, v RMSE at 0.5 s, per held-out family and seed"]
    w = claims["heading beats or ties (within 2 %) world, w RMSE at 0.5 s, per held-out family and seed"]
    assert (v.ours, v.verdict, w.ours, w.verdict) == ("3/3", "met", "2/3", "different")
    mv = claims["heading vs world: v RMSE at 0.5 s, mean over held-out families"]
    mw = claims["heading vs world: w RMSE at 0.5 s, mean over held-out families"]
    assert mv.verdict == "met" and mv.ours.startswith("-3 %") and mv.paper == "-6.2 %"  # -3.4 % >= 3.1 %
    mean_v = X._heading_changes([seed0], "0.5", "v")[1][0]
    assert math.isclose(mean_v, (-0.10 + 0.019 - 0.02) / 3, rel_tol=1e-12)
    assert mw.verdict == "not met"  # +1 %
    seed1 = _heading_rows([-0.01, 0.03, -0.01], [-0.01, -0.01, -0.01])
    both = {c.claim: c for c in X.claims_heading(seed0, [seed0, seed1])}
    assert both[v.claim].ours == "5/6" and both[v.claim].verdict == "different"
    tiny = _heading_rows([-0.01, -0.01, -0.01], [0.0, 0.0, 0.0])  # -1 % vs -6.2 %: sign, under half
    assert {c.claim: c for c in X.claims_heading(tiny, [tiny])}[mv.claim].verdict == "different"
    fails = _heading_rows([0.05, 0.05, 0.01], [0.0, 0.0, 0.0])  # 1/3 < 2/3
    assert {c.claim: c for c in X.claims_heading(fails, [fails])}[v.claim].verdict == "not met"
    assert X.claims_heading([{"reference": "a", "variant": "world", "v_rmse_0.1s": 1.0}], [[]]) == []


def test_output_form_claims_follow_the_relative_rule():
    """residual / direct - 1 = -50 % (docs -52 % in p: met), -10 % (v, docs -48 %: different), +10 %
    (attitude, docs -26 %: not met); residual vs continuous -13 % p (docs -13 %): met."""
    def row(variant, p, v, att):
        return {"variant": variant, "p_rmse_0.5s": p, "v_rmse_0.5s": v, "att_deg_0.5s": att}

    rows = [row("discrete_residual", 0.05, 0.9, 1.1), row("discrete_direct", 0.1, 1.0, 1.0),
            row("continuous", 0.05 / 0.87, 0.9, 2.0)]
    claims = {c.claim: c for c in X.claims_output_form(rows, [rows])}
    direct = [claims[f"residual vs discrete_direct: {q} RMSE of 0.5 s rollouts"] for q in
              ("position", "velocity", "attitude")]
    assert [c.verdict for c in direct] == ["met", "different", "not met"]
    assert direct[0].paper == "0.0631 vs 0.133 (-52 %)" and direct[0].ours.startswith("-50 %")
    cont = [claims[f"residual vs continuous: {q} RMSE of 0.5 s rollouts"] for q in
            ("position", "velocity", "attitude")]
    assert [c.verdict for c in cont] == ["met", "not met", "met"]  # -13 %; 0 % (sign 0); -45 %
    only = [r for r in rows if r["variant"] != "continuous"]
    assert len(X.claims_output_form(only, [only])) == 3  # no continuous row: no claim about it


@pytest.mark.slow  # trainings, four almpc subprocesses
def test_study_heading_rows_equal_almpc_study_lofo(tiny_nanobench, tmp_path):
    """The section's rows are the numbers of `almpc study lofo --kinds discrete --no-identify
    --discrete-args "--frame heading"` on the same flights and budget, exactly; the subprocesses' CPU
    time is counted for the section; the report draws both figures."""
    from almpc.cli import main

    params = {"data": str(tiny_nanobench), "families": ("oval",), "frames": ("heading",), "epochs": 1,
              "patience": 0, "horizons": (0.1, 0.5)}
    done, result = _run(tmp_path / "r", "study_heading", {"params": params, "seeds": 1})
    assert done["counts"] == {"cached": 0, "new": 1, "failed": 0}
    fold = result.flights[0][0]["result"]["folds"][0]
    assert fold["subprocess_cpu_s"] > 0.5 and result.cpu_s >= fold["subprocess_cpu_s"]  # imports alone
    out = tmp_path / "lofo"
    assert main(["study", "lofo", "--data", str(tiny_nanobench), "--out", str(out), "--families", "oval",
                 "--kinds", "discrete", "--no-identify", "--horizons", "0.1,0.5", "--discrete-args",
                 "--frame heading", "--", "--epochs", "1", "--patience", "0", "--seed", "0", "--dt", "0.01",
                 "--loss", "cauchy", "--loss-scale", "1", "--threads", "1"]) == 0
    theirs = json.loads((out / "oval" / "evaluation.json").read_text())
    assert not any((out / "oval" / f).exists() for f in ("continuous.npz", "physics_identified.json"))
    rows = {r["variant"]: r for r in result.per_seed[0]}
    assert set(rows) == {"heading", "constant_velocity"}
    for variant, model in (("heading", "discrete"), ("constant_velocity", "constant_velocity")):
        for h in ("0.1", "0.5"):
            for q in ("v", "w"):
                ref = theirs["models"][model][h][f"{q}_rmse"]
                assert rows[variant][f"{q}_rmse_{h}s"] == ref, (variant, h, q)
    assert rows["heading"]["held_out_flights"] == theirs["flights"] == 1
    assert "--frame heading" in result.command and "--kinds discrete --no-identify" in result.command
    _report_draws(tmp_path, result, 2, "Verdicts, fixed before the run")


@pytest.mark.slow  # six trainings
def test_study_output_form_rows_equal_almpc_study_output_form(tiny_nanobench, tmp_path, capsys):
    """One task per variant gives the rows of `almpc study output_form --json` (all variants in one
    process) on the same flights and budget, exactly (the training wall time aside)."""
    from almpc.cli import main

    params = {"data": str(tiny_nanobench), "epochs": 1, "patience": 0}
    done, result = _run(tmp_path / "r", "study_output_form", {"params": params, "seeds": 1})
    assert done["counts"] == {"cached": 0, "new": 3, "failed": 0}
    capsys.readouterr()
    assert main(["study", "output_form", "--data", str(tiny_nanobench), "--vehicle", "crazyflie", "--epochs",
                 "1", "--patience", "0", "--seed", "0", "--json"]) == 0
    theirs = json.loads(capsys.readouterr().out)
    expected = [output_form_row({"variant": name, **entry}) for name, entry in theirs["results"].items()]
    ours = json.loads(json.dumps(result.per_seed[0]))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "train_s"} for r in rows]  # noqa: E731
    assert strip(ours) == strip(json.loads(json.dumps(expected)))
    assert result.command == ("almpc study output_form --data " + str(tiny_nanobench)
                              + " --vehicle crazyflie --epochs 1 --patience 0 --seed 0 --json")
    _report_draws(tmp_path, result, 1, "residual vs the other form")


def test_a_bad_fold_is_named(tmp_path):
    """A held-out family that is not in the data, or a frame that does not exist, fails the task with
    a line naming it."""
    from almpc.reproduce.own import heading_fold

    csv = tmp_path / "B2_circle_fast_rep1.csv"
    csv.write_text("t\n0\n")
    budget = {"epochs": 1, "patience": 0, "seed": 0, "dt": 0.01, "loss": "cauchy", "loss_scale": 1.0,
              "horizons": [0.1]}
    with pytest.raises(ValueError, match="study_heading families: 'oval' not in \\['circle'\\]"):
        heading_fold([str(csv)], "oval", "world", budget)
    with pytest.raises(ValueError, match="frames: expected names from"):
        heading_fold([str(csv)], "circle", "body", budget)
