"""Leave-one-family-out driver: family discovery, training folders, table layout."""

from __future__ import annotations

import pytest

from almpc.evaluation.lofo import families_in, link_folder, markdown_table


def _fake_nanobench(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for stem, kind in (("B2_circle_fast_rep1", "circle"), ("B2_circle_slow_rep1", "circle"),
                       ("B7_oval_fast_rep1", "oval"), ("X1_newfamily_rep1", None)):
        (data / f"{stem}.csv").write_text("t\n0\n")
        if kind:
            (data / f"{stem}_metadata.yaml").write_text(f"trajectory_type: {kind}\n")
    return data


def test_families_come_from_the_files_not_a_fixed_list(tmp_path):
    fams = families_in(_fake_nanobench(tmp_path))
    assert {k: sorted(p.name for p in v) for k, v in fams.items()} == {
        "circle": ["B2_circle_fast_rep1.csv", "B2_circle_slow_rep1.csv"],
        "oval": ["B7_oval_fast_rep1.csv"],
        "newfamily": ["X1_newfamily_rep1.csv"],  # no metadata: the B<k>_<word> name rule
    }


def test_training_folder_links_csv_and_metadata_of_the_other_families(tmp_path):
    data = _fake_nanobench(tmp_path)
    fams = families_in(data)
    others = [c for f, cs in fams.items() if f != "circle" for c in cs]
    folder = link_folder(tmp_path / "train", others)
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["B7_oval_fast_rep1.csv", "B7_oval_fast_rep1_metadata.yaml", "X1_newfamily_rep1.csv"]
    assert all((folder / n).is_symlink() and (folder / n).resolve().parent == data for n in names)
    link_folder(tmp_path / "train", others)  # idempotent: a rerun reuses the folder


def test_markdown_table_rows_and_missing_models():
    results = {"circle": {"flights": 3, "models": {
        "discrete": {"0.5": {"v_rmse": 0.1, "w_rmse": 0.2}},
        "physics": {"0.5": {"v_rmse": 1.0, "w_rmse": None}}}}}
    table = markdown_table(results, "0.5").splitlines()
    assert table[0].startswith("| held-out family | flights | v discrete | v continuous")
    assert "v physics | v physics_identified | v constant_velocity" in table[0]
    assert table[2] == "| circle | 3 | 0.100 | - | 1.000 | - | - | 0.200 | - | - | - | - |"
    with pytest.raises(KeyError):
        markdown_table({"x": {"models": {}}}, "0.5")  # a result without its flight count is a bug


def test_markdown_table_shows_diverged_windows_not_their_value():
    results = {"circle": {"flights": 3, "models": {
        "continuous": {"1.0": {"v_rmse": 0.4, "w_rmse": 0.9, "windows": 385, "diverged": 15,
                               "windows_total": 400}},
        "discrete": {"1.0": {"v_rmse": 0.2, "w_rmse": 0.3, "windows": 400, "diverged": 0,
                             "windows_total": 400}}}}}
    row = markdown_table(results, "1.0").splitlines()[2].split(" | ")
    assert row[2] == "0.200" and row[3] == "diverged in 15 of 400 windows; finite 385: 0.400"
    assert row[8] == "diverged in 15 of 400 windows; finite 385: 0.900"


def _rule_evaluations(tmp_path):
    """Two folds, two seeds of the rule's evaluation files (NanoBench norms and pooled RMSE)."""
    import json

    def h(v, w):
        return {"p_error_norm": v / 10, "v_error_norm": v, "w_error_norm": w, "attitude_error_rad": w / 10,
                "diverged": 0}

    evals = {("a", 0): {"heading": (1.0, 2.0), "physics_identified": (2.0, 4.0)},
             ("a", 1): {"heading": (2.0, 2.0)},
             ("b", 0): {"heading": (3.0, 3.0), "physics_identified": (3.0, 3.0)},
             ("b", 1): {"heading": (3.0, 6.0)}}
    for (fold, seed), models in evals.items():
        (tmp_path / fold).mkdir(exist_ok=True)
        body = {"seed": seed, "models": {m: {"0.1": h(*vw), "0.5": h(*vw)} for m, vw in models.items()}}
        (tmp_path / fold / f"eval_s{seed}.json").write_text(json.dumps(body))
        # the pooled RMSE files of the same rounds: w RMSE at 1.0 s = the 0.5 s error norm + 1
        rmse = {m: {"1.0": {"v_rmse": vw[0], "w_rmse": vw[1] + 1, "diverged": seed}}
                for m, vw in models.items()}
        (tmp_path / fold / f"rmse_s{seed}.json").write_text(json.dumps({"seed": seed, "models": rmse}))


def test_the_rule_summary_scores_ratios_to_the_identified_model_fold_by_fold(tmp_path):
    """Two folds, two seeds: the score is the mean of the v/w ratios at 0.1 and 0.5 s to the fold's
    physics_identified, folds weighted equally, then the mean and std over seeds (hand computed)."""
    from almpc.evaluation.lofo_rule import markdown, summary

    _rule_evaluations(tmp_path)
    out = summary(tmp_path)
    score = out["models"]["heading"]["score"]
    # seed 0: fold a ratios 0.5, 0.5 -> 0.5; fold b 1, 1 -> 1; mean 0.75. seed 1: a (1 + 0.5)/2 = 0.75,
    # b (1 + 2)/2 = 1.5 -> 1.125.
    assert score["seeds"] == {"0": 0.75, "1": 1.125}
    assert score["mean"] == pytest.approx(0.9375) and score["std_over_seeds"] == pytest.approx(0.1875)
    assert out["models"]["heading"]["v_error_norm@0.5"]["seeds"] == {"0": 2.0, "1": 2.5}
    assert out["models"]["physics_identified"]["score"]["mean"] == 1.0
    rows = markdown(out).splitlines()[2:]  # lowest score first
    assert rows[0].startswith("| heading | 2 | 2 | 2.2500 ± 0.2500 |")
    assert rows[1].startswith("| physics_identified | 1 | 2 |")
    assert out["models"]["heading"]["w_ratio_physics_identified@0.5"]["seeds"] == {"0": 0.75, "1": 1.25}
    assert out["models"]["heading"]["attitude_error_rad@0.1"]["seeds"] == {"0": 0.25, "1": 0.4}
    assert out["models"]["heading"]["w_rmse@1.0"]["seeds"] == {"0": 3.5, "1": 5.0}
    assert out["models"]["heading"]["rmse_diverged@1.0"]["seeds"] == {"0": 0.0, "1": 1.0}
    full = markdown(out).splitlines()
    header = next(line for line in full if line.startswith("| model | flies |"))
    def split(line):
        return [c.strip() for c in line.strip("| ").split(" | ")]

    cells = dict(zip(split(header), split(full[full.index(header) + 2]), strict=True))
    assert cells["model"] == "heading" and cells["w_rmse@1.0"] == "4.25" and cells["flies"] == "yes"


def test_bad_kinds_is_one_line_naming_the_option_before_any_work(tmp_path, capsys):
    from almpc.cli import main

    out = tmp_path / "out"
    code = main(["study", "lofo", "--data", str(_fake_nanobench(tmp_path)), "--out", str(out), "--families",
                 "circle", "--kinds", "discrete,lstm", "--no-identify"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--kinds: expected a non-empty subset of ('discrete', 'continuous')" in err[0]
    assert not (out / "circle").exists()


def test_the_rule_summary_through_almpc_study(tmp_path, capsys):
    from almpc.cli import main

    _rule_evaluations(tmp_path)
    assert main(["study", "model_rule", "--data", str(tmp_path), "--out", str(tmp_path), "--summary"]) == 0
    table = (tmp_path / "table.md").read_text()
    assert table.splitlines()[2].startswith("| heading | 2 | 2 |") and "| model | flies |" in table
    assert (tmp_path / "summary.json").is_file() and "| heading |" in capsys.readouterr().out


def test_the_rule_refuses_an_unknown_round_before_any_work(tmp_path, capsys):
    from almpc.cli import main

    data = _fake_nanobench(tmp_path)
    out = tmp_path / "out"
    assert main(["study", "model_rule", "--data", str(data), "--out", str(out), "--rounds", "s0,nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rounds: ['nope'] not among the rounds" in err[0]
    assert not any(p.is_dir() for p in out.iterdir())  # no fold was started
