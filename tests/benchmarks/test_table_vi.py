"""Table VI in the paper's form (almpc.benchmarks.table_vi) at tiny sizes: a trained 8-8 network and the
shipped model on a short transposed-parabola replay, in process and through the acados script."""

from __future__ import annotations

import copy
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from almpc.benchmarks import table_vi as tv

REPO = Path(__file__).resolve().parents[2]
TINY = tv.TrainingRecipe(flights=2, flight_duration=1.0, epochs=2, patience=0)
KW = {"calls": 6, "warmup": 2, "seed": 0, "recipe": TINY, "lead_s": 0.2}


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    """$ALMPC_CACHE_DIR in a temporary folder for the module (the acados script's worker reads it)."""
    base = tmp_path_factory.mktemp("almpc_cache")
    before = os.environ.get("ALMPC_CACHE_DIR")
    os.environ["ALMPC_CACHE_DIR"] = str(base)
    yield base
    if before is None:
        os.environ.pop("ALMPC_CACHE_DIR")
    else:
        os.environ["ALMPC_CACHE_DIR"] = before


@pytest.fixture(scope="module")
def tiny(cache_env):
    return tv.run_table_vi([[8, 8]], **KW)


def test_rows_of_the_shipped_and_the_trained_network(tiny):
    shipped, trained = tiny["rows"]
    assert (shipped["architecture"], shipped["model"]) == ("64-32-32", "shipped")
    assert trained["architecture"] == "8-8" and trained["model"].startswith("trained (8-8_seed0_")
    for row in (shipped, trained):
        assert row["solves"] == 6 and row["non_success"] == 0
        assert row["active_bounds_share"] == 1.0 and row["qp_ipm_iterations_mean"] > 1  # parabola after 0.2 s
        assert 0 < row["linearize_ms_median"] and 0 < row["assembly_ms_median"] and 0 < row["qp_ms_median"]
        assert row["linearize_ms_median"] + row["qp_ms_median"] < row["rti_ms_median"] <= row["rti_ms_p99"]
        assert row["update_ms_median"] + row["unscented_ms_median"] < row["adaptive_step_ms_median"]
        assert row["adaptive_over_nominal"] == pytest.approx(
            row["adaptive_step_ms_median"] / row["nominal_step_ms_median"], rel=1e-12)
        assert row["acados"].startswith("skipped (no acados Python")
    # the shipped network replays its own recording: the recorded u0 exactly; another network does not
    assert shipped["u0_max_abs_diff"] <= 1e-12 < trained["u0_max_abs_diff"]
    assert tiny["flight"] == "paper250/adaptive/default/transposed_parabola" and tiny["lead_s"] == 0.2
    assert tiny["acados"].startswith("skipped (") and tiny["recipe"]["epochs"] == 2


def test_the_trained_network_is_cached_and_trained_on_the_collection(tiny, cache_env):
    from almpc.models.files import load_model, read_header

    (path,) = tv.trained_models([[8, 8]], TINY, 0)  # found, not trained again
    assert path.parent == cache_env / "table_vi" and path.name in tiny["rows"][1]["model"]
    mtime = path.stat().st_mtime_ns
    assert tv.trained_models([[8, 8]], TINY, 0) == [path] and path.stat().st_mtime_ns == mtime
    model = load_model(path, kind="discrete")
    assert model.hidden_sizes == (8, 8) and model.dt == 0.05
    assert (model.frame, model.position_update) == ("heading", "trapezoid")
    prov = read_header(path)["provenance"]
    assert prov["config"]["recipe"] == {"flights": 2, "flight_duration": 1.0, "epochs": 2, "patience": 0,
                                        "val_fraction": 0.25}
    assert prov["metrics"]["epochs_run"] == 2 and np.isfinite(prov["metrics"]["val_one_step"]["v_rmse"])
    # the key: architecture, recipe, seed
    others = [tv.model_path((8, 8), TINY, 1), tv.model_path((8, 4), TINY, 0),
              tv.model_path((8, 8), tv.TrainingRecipe(flights=2, flight_duration=1.0, epochs=3), 0)]
    assert len({path, *others}) == 4


def test_collection_takes_evenly_spaced_flights_of_the_plan():
    from almpc.systems.vehicles import PAPER_QUADROTOR
    from almpc.trajectories.collection import collection_plan

    plan = collection_plan(PAPER_QUADROTOR)
    picked = [plan[int(i)] for i in np.linspace(0, len(plan) - 1, 4).round()]
    assert [p.family for p in picked] == ["line", "circle", "parabola", "lemniscate"]


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="TrainingRecipe.flights"):
        tv.TrainingRecipe(flights=0)
    with pytest.raises(ValueError, match="TrainingRecipe.val_fraction"):
        tv.TrainingRecipe(flights=1, val_fraction=0.2)
    with pytest.raises(ValueError, match="calls"):
        tv.run_table_vi([[8]], calls=0)
    with pytest.raises(ValueError, match="architectures"):
        tv.run_table_vi([[8, 0]], calls=3)
    with pytest.raises(ValueError, match="models"):
        tv.run_table_vi([[8]], calls=3, models={"64-64-32": "x.npz"})
    with pytest.raises(ValueError, match="lead_s"):
        tv.run_table_vi([[8]], calls=3, lead_s=-1.0)


@pytest.mark.slow
def test_through_the_acados_script_without_acados_same_rows(tiny, cache_env, monkeypatch):
    """The acados route end to end with a Python that has no acados (this one): the script runs almpc
    in its worker and says skipped; the rows have the in-process route's keys and the same replay."""
    monkeypatch.delenv("ALMPC_ACADOS_PYTHON", raising=False)
    out = tv.run_table_vi([[8, 8]], **KW, acados_python=sys.executable,
                          side_by_side=REPO / "benchmarks" / "acados_side_by_side.py", acados_timeout_s=300)
    assert out["acados"].startswith("skipped (No module named")
    assert [r["architecture"] for r in out["rows"]] == ["64-32-32", "8-8"]
    for ours, theirs in zip(out["rows"], tiny["rows"], strict=True):
        assert set(ours) == set(theirs) and ours["model"] == theirs["model"]
        assert ours["solves"] == 6 and ours["active_bounds_share"] == 1.0
    assert out["rows"][0]["u0_max_abs_diff"] <= 1e-12  # the script's worker replays the same recording


def test_rows_from_the_script_carry_acados_and_the_ratio():
    control = {k: 1.0 for k in ("step_ms_median", "step_ms_p99", "update_ms_median", "unscented_ms_median",
                                "mpc_ms_median")}
    mpc = {"rti_ms_median": 1.5, "rti_ms_p99": 3.0, "linearize_ms_median": 0.1, "assembly_ms_median": 0.05,
           "qp_ms_median": 1.0, "qp_ipm_iterations_mean": 9.0, "active_bounds_share": 1.0,
           "u0_max_abs_diff": 0.0}
    acados = {"rti_ms_median": 6.0, "rti_ms_p99": 9.0, "acados_solve_ms_median": 4.0,
              "linearize_ms_median": 2.0, "assembly_ms_median": 0.2, "qp_ms_median": 1.0,
              "qp_ipm_iterations_mean": 10.0}
    rep = {"almpc_by_backend": {"auto": mpc}, "acados": acados,
           "rounds": [{"almpc_by_backend": {"auto": {"solves": 6, "statuses": {"success": 8}}}}],
           "control": {"nominal[auto]": control, "adaptive[auto]": {**control, "step_ms_median": 2.0}}}
    summary = {"acados": "FULL_CONDENSING_HPIPM", "qp_backends": ["auto"],
               "replays": [rep, copy.deepcopy(rep)]}
    rows = tv.rows_from_side_by_side(summary, ["shipped", "/c/8-8_seed0_x.npz"], ["64-32-32", "8-8"])
    assert [r["model"] for r in rows] == ["shipped", "trained (8-8_seed0_x.npz)"]
    row = rows[1]
    assert row["acados"] == "same run" and row["acados_rti_ms_median"] == 6.0
    assert row["ratio_almpc_over_acados"] == 0.25 and row["ratio_almpc_over_acados_solve"] == 0.375
    assert row["adaptive_over_nominal"] == 2.0 and row["non_success"] == 0
    with pytest.raises(ValueError, match="summary: expected 3 replays"):
        tv.rows_from_side_by_side(summary, ["shipped", "a", "b"], ["x", "y", "z"])
