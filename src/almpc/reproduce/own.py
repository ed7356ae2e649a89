"""This project's own studies as report sections: the soak flight (:mod:`almpc.experiments.soak`)
and the beyond-the-paper model-learning study (:mod:`almpc.experiments.studies.losses_and_data_size`,
docs/beyond_paper.md). The faults table is an ordinary experiment section (``almpc experiment
faults``, every flight one task).

- soak: one call task per seed (the whole flight on one worker: its step times and memory are the
  measurement), rows per simulated minute;
- study: one call task per (held-out family, variant, seed): load the NanoBench flights, split the
  pool of the other families as ``almpc train`` does, train, evaluate on the held-out family;
- study_heading: one call task per (held-out family, frame, seed): ``almpc study lofo``'s fold
  (:func:`almpc.evaluation.lofo.run_family`, its ``almpc train`` and ``almpc evaluate-prediction``
  subprocesses) with the discrete model in the world or heading frame;
- study_output_form: one call task per (variant, seed): ``almpc study output_form``'s training and
  evaluation of one output form (:func:`almpc.experiments.studies.output_form.run_output_form`).

Every task's hash holds the bytes of the CSV and metadata files it reads (the trainings use no
model file).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from almpc.io import number_or_nan

# --- soak ----------------------------------------------------------------------------------------------


def soak_rows(seed: int, minutes: float, fault_every: float, minute_s: float, model_path: str | None) -> list:
    """(on a worker) :func:`almpc.experiments.soak.run_soak` into a temporary folder -> its rows."""
    from almpc.experiments.paper import ExperimentConfig
    from almpc.experiments.soak import run_soak

    with tempfile.TemporaryDirectory() as tmp:
        cfg = ExperimentConfig(out=tmp, seed=seed, seeds=1, model_path=model_path)
        return run_soak(cfg, minutes=minutes, fault_every=fault_every, plot=False, minute_s=minute_s)


def run_soak_section(cfg, engine, log: list) -> list[dict]:
    """One seed: the soak flight as one task -> its per-minute rows (``cfg.params``: ``minutes``,
    ``fault_every``, ``minute_s``)."""
    from almpc.reproduce.table_iv import model_files

    p = cfg.params
    files = (cfg.model_path,) if cfg.model_path else model_files("paper250")
    rows = engine.call(
        "almpc.reproduce.own:soak_rows",
        {
            "seed": cfg.seed,
            "minutes": float(p.get("minutes", 3.0)),
            "fault_every": float(p.get("fault_every", 20.0)),
            "minute_s": float(p.get("minute_s", 60.0)),
            "model_path": cfg.model_path,
        },
        files=files,
        label=f"soak s{cfg.seed}",
    )
    log.append(
        {
            "label": f"soak_s{cfg.seed}",
            "controller": "adaptive",
            "scenario": "",
            "reference": "",
            "options": {},
            "result": {"rows": rows},
        }
    )
    return rows


def soak_command(cfg) -> str:
    p = cfg.params
    return (
        f"almpc experiment soak --minutes {float(p.get('minutes', 3.0)):g} --seeds {cfg.seeds} "
        f"--seed {cfg.seed} (statistics every {float(p.get('minute_s', 60.0)):g} s, a fault every "
        f"~{float(p.get('fault_every', 20.0)):g} s)"
    )


# --- beyond the paper: robust losses and data size, leave one family out -------------------------------
def study_fold(files: list[str], family: str, variant: str, changes: dict, budget: dict) -> dict:
    """(on a worker) One fold: train ``changes`` (TrainConfig fields, ``fraction``) on every family
    but ``family``, evaluate on ``family`` -> the study's row (``errors[horizon]``: v/w RMSE)."""
    import dataclasses

    import torch

    from almpc.evaluation.data import load_evaluation_data
    from almpc.evaluation.lofo import link_folder
    from almpc.experiments.studies.losses_and_data_size import (
        StudyBudget,
        evaluate_model,
        leave_one_family_out,
        scaled_budget,
        train_fold,
    )
    from almpc.learning.offline import TrainConfig

    torch.set_num_threads(1)  # as the study's command line: one thread, reproducible sums
    b = StudyBudget(**{**budget, "horizons_s": tuple(budget.get("horizons_s", (0.1, 0.5)))})
    with tempfile.TemporaryDirectory() as tmp:
        flights = load_evaluation_data(
            link_folder(Path(tmp) / "d", [Path(f) for f in files]), "crazyflie"
        ).flights
    pool, held = leave_one_family_out(flights, family)
    fraction = float(changes.get("fraction", 1.0))
    base = TrainConfig(epochs=b.epochs, patience=b.patience, seed=b.seed)
    config = scaled_budget(
        dataclasses.replace(base, **{k: v for k, v in changes.items() if k != "fraction"}), fraction
    )
    model, info = train_fold(pool, config, b, fraction=fraction, vehicle="crazyflie", cache=None)
    return {
        "family": family,
        "variant": variant,
        "held_out_flights": len(held),
        **info,
        "kind": config.kind,
        "loss": config.loss,
        "loss_scale": config.loss_scale,
        "errors": evaluate_model(model, held, b),
    }


def study_variants(names) -> dict[str, dict]:
    """``{tag: changes}`` of the study's variants by tag (``mse``, ``huber_c1``, ``cauchy_c1``,
    ``discrete_f0.25``, ``continuous_f1``, ...)."""
    from almpc.experiments.studies.losses_and_data_size import curve_variants, loss_variants

    known = {**loss_variants(), **curve_variants()}
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"study variants: expected tags from {sorted(known)}, got {bad}")
    return {n: known[n] for n in names}


def run_study_section(cfg, engine, log: list) -> list[dict]:
    """One seed: every (family, variant) fold as a task -> rows per (family, variant), v/w RMSE per
    horizon (``cfg.params``: ``families``, ``variants``, ``epochs``, ``patience``, ``per_family``)."""
    from almpc.reproduce.real_flights import data_dir, hashed_files, nanobench_files

    p = cfg.params
    files = nanobench_files(data_dir(p), p.get("per_family"))
    variants = study_variants(p.get("variants", ("mse", "huber_c1", "cauchy_c1")))
    budget = {
        "epochs": int(p.get("epochs", 40)),
        "patience": int(p.get("patience", 10)),
        "seed": cfg.seed,
        "horizons_s": [float(h) for h in p.get("horizons", (0.1, 0.5))],
    }
    folds = [
        (fam, tag) for fam in p.get("families", ("circle", "figure_eight", "trefoil")) for tag in variants
    ]

    def one(fold):
        fam, tag = fold
        return engine.call(
            "almpc.reproduce.own:study_fold",
            {"files": files, "family": fam, "variant": tag, "changes": variants[tag], "budget": budget},
            files=hashed_files(files),
            label=f"study {fam} {tag} s{cfg.seed}",
        )

    done = engine.map_threads(one, folds)  # every fold's task at once
    log.append(
        {
            "label": f"study_s{cfg.seed}",
            "controller": "",
            "scenario": "",
            "reference": "",
            "options": {},
            "result": {"folds": done},
        }
    )
    rows = []
    for r in done:
        row = {
            "reference": r["family"],
            "variant": r["variant"],
            "status": "completed",
            "crashed": False,
            "crash_reason": "",
            "train_flights": r["train_flights"],
            "epochs_run": r["epochs_run"],
            "train_s": r["wall_s"],
        }
        for h, e in r["errors"].items():
            row[f"v_rmse_{h}s"] = number_or_nan(e.get("v_rmse"))
            row[f"w_rmse_{h}s"] = number_or_nan(e.get("w_rmse"))
        rows.append(row)
    return rows


def study_command(cfg) -> str:
    """The study driver's commands that train and evaluate the same folds (``losses`` for the loss
    variants, ``curve`` for the data-size ones; per seed)."""
    p = cfg.params
    fams = ",".join(p.get("families", ("circle", "figure_eight", "trefoil")))
    tags = list(p.get("variants", ("mse", "huber_c1", "cauchy_c1")))
    common = (f"--data {p.get('data') or '../shared/data/nanobench'} --families {fams} "
              f"--epochs {p.get('epochs', 40)} --patience {p.get('patience', 10)} --seed {cfg.seed}")
    losses = [t for t in tags if "_f" not in t]
    parts = []
    if losses:
        pairs = ",".join("mse:1" if t == "mse" else t.replace("_c", ":") for t in losses)
        parts.append(f"python -m almpc.experiments.studies.losses_and_data_size losses {common} "
                     f"--losses {pairs} "
                     "--out runs/losses.json")
    fractions = sorted({t.split("_f")[1] for t in tags if "_f" in t})
    if fractions:
        parts.append(f"python -m almpc.experiments.studies.losses_and_data_size curve {common} "
                     f"--fractions {','.join(fractions)},1 --out runs/curve.json")
    sub = f" (the first {p['per_family']} CSV file(s) of each family)" if p.get("per_family") else ""
    return " ; ".join(parts) + sub




def data_files(csvs: list[str]) -> tuple[str, ...]:
    """The files a study task reads: each CSV and its metadata (their bytes enter the task's hash)."""
    meta = [str(Path(c).with_name(Path(c).stem + "_metadata.yaml")) for c in csvs]
    return tuple(csvs) + tuple(m for m in meta if Path(m).is_file())


def _subset_note(p: dict) -> str:
    per = p.get("per_family")
    return f" (DIR: a folder of links to the first {per} CSV file(s) of each family)" if per else ""


# --- beyond the paper: the heading frame, leave one family out (docs/beyond_paper.md) --------------------
HEADING_FRAMES = ("world", "heading")


def heading_train_args(budget: dict) -> list[str]:
    """The ``almpc train`` options of every fold (docs/beyond_paper.md, "Heading frame on real data")."""
    return ["--epochs", str(budget["epochs"]), "--patience", str(budget["patience"]), "--seed",
            str(budget["seed"]), "--dt", f"{budget['dt']:g}", "--loss", budget["loss"], "--loss-scale",
            f"{budget['loss_scale']:g}", "--threads", "1"]


def heading_fold(files: list[str], family: str, frame: str, budget: dict) -> dict:
    """(on a worker) One fold of ``almpc study lofo --kinds discrete --no-identify --discrete-args
    "--frame FRAME"`` (its :func:`~almpc.evaluation.lofo.run_family`: ``almpc train`` and ``almpc
    evaluate-prediction`` as subprocesses): train the discrete model on every family of ``files`` but
    ``family``, evaluate on ``family`` -> ``{"family", "frame", "flights", "train": {...}, "models":
    {model: {horizon: {"v_rmse", "w_rmse", "windows", "diverged"}}}, "subprocess_cpu_s"}``
    (``constant_velocity`` and ``physics`` too; the CPU seconds of the two subprocesses, which the
    engine's per-task clock does not see)."""
    import os
    import time

    from almpc.evaluation.lofo import families_in, link_folder, run_family
    from almpc.models.files import read_header

    if frame not in HEADING_FRAMES:
        raise ValueError(f"study_heading frames: expected names from {HEADING_FRAMES}, got {frame!r}")
    start, children = time.perf_counter(), os.times()
    with tempfile.TemporaryDirectory() as tmp:
        data = link_folder(Path(tmp) / "data", [Path(f) for f in files])
        fams = families_in(data)
        if family not in fams:
            raise ValueError(f"study_heading families: {family!r} not in {sorted(fams)}")
        others = [c for f, cs in fams.items() if f != family for c in cs]
        horizons = ",".join(f"{float(h):g}" for h in budget["horizons"])
        result = run_family(data, family, others, Path(tmp) / "out", heading_train_args(budget), horizons,
                            log=lambda _: None, discrete_args=("--frame", frame), kinds=("discrete",),
                            identify=False)
        prov = read_header(Path(tmp) / "out" / family / "discrete.npz")["provenance"]
    now = os.times()
    keep = ("v_rmse", "w_rmse", "windows", "diverged")
    return {
        "family": family,
        "frame": frame,
        "flights": result["flights"],
        "fold_s": time.perf_counter() - start,
        "subprocess_cpu_s": (now.children_user - children.children_user)
        + (now.children_system - children.children_system),
        "train": {"epochs_run": prov["metrics"]["epochs_run"], "best_epoch": prov["metrics"]["best_epoch"],
                  "train_flights": len(prov["config"]["train_flights"]),
                  "val_flights": len(prov["config"]["val_flights"])},
        "models": {m: {h: {k: s.get(k) for k in keep} for h, s in by_h.items()}
                   for m, by_h in result["models"].items()},
    }


def heading_budget(cfg) -> dict:
    p = cfg.params
    return {"epochs": int(p.get("epochs", 300)), "patience": int(p.get("patience", 30)), "seed": cfg.seed,
            "dt": float(p.get("dt", 0.01)), "loss": str(p.get("loss", "cauchy")),
            "loss_scale": float(p.get("loss_scale", 1.0)),
            "horizons": [float(h) for h in p.get("horizons", (0.1, 0.5, 1.0))]}


def heading_families(p: dict) -> list[str]:
    """``params["families"]`` or every family of the data (as the NanoBench loader reads them)."""
    from almpc.evaluation.lofo import families_in
    from almpc.reproduce.real_flights import data_dir

    return list(p.get("families") or sorted(families_in(data_dir(p))))


def run_heading_section(cfg, engine, log: list) -> list[dict]:
    """One seed: every (held-out family, frame) fold as a task -> rows per (family, frame) and one
    ``constant_velocity`` row per family, v/w pooled RMSE on the held-out family per horizon
    (``cfg.params``: ``families``, ``frames``, ``epochs``, ``patience``, ``per_family``, ``horizons``,
    ``dt``, ``loss``, ``loss_scale``)."""
    from almpc.reproduce.real_flights import data_dir, nanobench_files

    p = cfg.params
    files = nanobench_files(data_dir(p), p.get("per_family"))
    budget = heading_budget(cfg)
    frames = tuple(p.get("frames", HEADING_FRAMES))
    folds = [(fam, frame) for fam in heading_families(p) for frame in frames]

    def one(fold):
        fam, frame = fold
        return engine.call(
            "almpc.reproduce.own:heading_fold",
            {"files": files, "family": fam, "frame": frame, "budget": budget},
            files=data_files(files),
            label=f"study_heading {fam} {frame} s{cfg.seed}",
        )

    done = engine.map_threads(one, folds)
    for r in done:  # the trainings and evaluations ran in subprocesses of the tasks (new or cached)
        engine.add_cpu(r.get("subprocess_cpu_s", 0.0))
    log.append({"label": f"study_heading_s{cfg.seed}", "controller": "", "scenario": "", "reference": "",
                "options": {}, "result": {"folds": done}})
    rows, baseline = [], {}
    for r in done:
        rows.append(_heading_row(r, r["frame"], r["models"].get("discrete", {})))
        baseline.setdefault(r["family"], r)
    for r in baseline.values():  # the same flights and windows in every frame's evaluation
        rows.append(_heading_row(r, "constant_velocity", r["models"].get("constant_velocity", {})))
    return rows


def _heading_row(r: dict, variant: str, by_h: dict) -> dict:
    row = {"reference": r["family"], "variant": variant, "status": "completed", "crashed": False,
           "crash_reason": "", "held_out_flights": r["flights"]}
    if variant in HEADING_FRAMES:
        row |= {"train_flights": r["train"]["train_flights"], "epochs_run": r["train"]["epochs_run"],
                "best_epoch": r["train"]["best_epoch"]}
    for h, e in by_h.items():
        row[f"v_rmse_{h}s"] = number_or_nan(e.get("v_rmse"))
        row[f"w_rmse_{h}s"] = number_or_nan(e.get("w_rmse"))
        row[f"diverged_{h}s"] = int(e.get("diverged") or 0)
    return row


def heading_command(cfg) -> str:
    """``almpc study lofo`` once per frame: the discrete model only, no identified physics."""
    p = cfg.params
    b = heading_budget(cfg)
    data = "DIR" if p.get("per_family") else str(p.get("data") or "../shared/data/nanobench")
    h = ",".join(f"{x:g}" for x in b["horizons"])
    fams = f" --families {','.join(p['families'])}" if p.get("families") else ""
    parts = [f"almpc study lofo --data {data} --out runs/study_heading/{frame}_s{cfg.seed}{fams} --kinds "
             f"discrete --no-identify --horizons {h} --discrete-args \"--frame {frame}\" -- "
             + " ".join(heading_train_args(b)) for frame in p.get("frames", HEADING_FRAMES)]
    return " ; ".join(parts) + _subset_note(p)


# --- beyond the paper: the output form of the learned model (docs/models.md) ---------------------------
OUTPUT_FORM_VARIANTS = ("discrete_residual", "discrete_direct", "continuous")
OUTPUT_FORM_VEHICLE = "crazyflie"


def output_form_fold(files: list[str], variant: str, budget: dict) -> dict:
    """(on a worker) One variant of ``almpc study output_form --data DIR --vehicle crazyflie``: load
    ``files``, split as ``almpc train`` does, train, evaluate on the validation flights -> the
    study's entry for the variant plus ``dt``, ``train_flights``, ``val_flights``."""
    import torch

    from almpc.data.sources import load_flights
    from almpc.evaluation.lofo import link_folder
    from almpc.experiments.studies.output_form import VARIANTS, run_output_form

    if variant not in VARIANTS:
        raise ValueError(f"study_output_form variants: expected names from {tuple(VARIANTS)}, "
                         f"got {variant!r}")
    torch.set_num_threads(1)  # as the study's command line
    with tempfile.TemporaryDirectory() as tmp:
        flights, _ = load_flights(link_folder(Path(tmp) / "d", [Path(f) for f in files]), OUTPUT_FORM_VEHICLE)
    done = run_output_form(flights, vehicle=OUTPUT_FORM_VEHICLE, dt=budget.get("dt"), seed=budget["seed"],
                           epochs=budget["epochs"], patience=budget["patience"],
                           variants={variant: VARIANTS[variant]})
    return {"variant": variant, "dt": done["dt"], "train_flights": done["train_flights"],
            "val_flights": done["val_flights"], **done["results"][variant]}


def output_form_budget(cfg) -> dict:
    p = cfg.params
    dt = p.get("dt")
    return {"epochs": int(p.get("epochs", 100)), "patience": int(p.get("patience", 30)), "seed": cfg.seed,
            "dt": None if dt is None else float(dt)}


def run_output_form_section(cfg, engine, log: list) -> list[dict]:
    """One seed: every output form as a task -> one row per variant: one-step and 0.1 / 0.5 s rollout
    errors on the validation flights (``cfg.params``: ``variants``, ``epochs``, ``patience``,
    ``per_family``, ``dt``)."""
    from almpc.reproduce.real_flights import data_dir, nanobench_files

    p = cfg.params
    files = nanobench_files(data_dir(p), p.get("per_family"))
    budget = output_form_budget(cfg)

    def one(variant):
        return engine.call(
            "almpc.reproduce.own:output_form_fold",
            {"files": files, "variant": variant, "budget": budget},
            files=data_files(files),
            label=f"study_output_form {variant} s{cfg.seed}",
        )

    done = engine.map_threads(one, tuple(p.get("variants", OUTPUT_FORM_VARIANTS)))
    log.append({"label": f"study_output_form_s{cfg.seed}", "controller": "", "scenario": "", "reference": "",
                "options": {}, "result": {"variants": done}})
    return [output_form_row(r) for r in done]


def output_form_row(r: dict) -> dict:
    """The report's row of one variant's entry (of the section's task or of the command's JSON)."""
    s = r["one_step"]
    row = {"reference": "validation flights", "variant": r["variant"], "status": "completed",
           "crashed": False, "crash_reason": "", "epochs_run": r["epochs_run"], "best_epoch": r["best_epoch"],
           "train_s": r["wall_s"], "one_step_v_rmse": number_or_nan(s["v_rmse"]),
           "one_step_w_rmse": number_or_nan(s["w_rmse"]),
           "one_step_att_deg": number_or_nan(s["attitude_rmse_deg"])}
    for key, e in r.items():
        if key.startswith("rollout_"):
            h = key[len("rollout_"):]  # "0.5s"
            row[f"p_rmse_{h}"] = number_or_nan(e["p_rmse"])
            row[f"v_rmse_{h}"] = number_or_nan(e["v_rmse"])
            row[f"att_deg_{h}"] = number_or_nan(e["attitude_rmse_deg"])
    return row


def output_form_command(cfg) -> str:
    p = cfg.params
    b = output_form_budget(cfg)
    data = "DIR" if p.get("per_family") else str(p.get("data") or "../shared/data/nanobench")
    dt = f" --dt {b['dt']:g}" if b["dt"] is not None else ""
    return (f"almpc study output_form --data {data} --vehicle {OUTPUT_FORM_VEHICLE} --epochs {b['epochs']} "
            f"--patience {b['patience']} --seed {cfg.seed}{dt} --json" + _subset_note(p))
