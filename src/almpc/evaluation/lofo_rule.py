"""Leave-one-family-out comparison of model candidates, several seeds, the NanoBench metric.

The decision rule it serves is written in docs/results_prediction.md ("The decision rule"). For every
trajectory family F found in ``--data`` (read from the files, never a fixed list):

1. a folder of links to the other families' files (:func:`almpc.evaluation.lofo.link_folder`);
2. ``almpc identify`` on it (``F/physics_identified.json``): the ``physics_identified`` baseline, and
   the PWM -> thrust map every thrust-input candidate is trained with (``--input-map FILE``), so the
   held-out family is in neither;
3. ``almpc train`` of every candidate of :data:`CANDIDATES` for each of its seeds;
4. the NanoBench metric (:func:`almpc.evaluation.error_norms.evaluate_error_norms`) of the models of
   one round (:data:`ROUNDS`) on F's flights, in this process: ``F/eval_<round>.json``.

Every step is skipped when its output exists, so the study runs in chunks (``timeout 840 python -m
almpc.evaluation.lofo_rule ...`` repeated until it prints ``done``); ``--summary`` then writes the
table over folds and seeds (``summary.json``, ``table.md``).

    nice python -m almpc.evaluation.lofo_rule --data ../shared/data/nanobench --out runs/lofo_rule
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from almpc.io import dumps_strict

from .lofo import almpc, families_in, link_folder

COMMON = ("--vehicle", "crazyflie", "--dt", "0.01", "--no-progress")
SHIPPED_RECIPE = ("--frame", "heading", "--loss", "cauchy", "--loss-scale", "1")
ONE_STEP_BUDGET = ("--epochs", "10", "--patience", "4")
LONGER_BUDGET = ("--epochs", "300", "--patience", "30")  # the shipped model's
LSTM_RECIPE = ("--hidden", "64", "--history", "10", "--rollout-steps", "50", "--window-stride", "20")
# name -> (kind, train options, flies: the MPC can fly it); seeds and order: ROUNDS.
CANDIDATES = {
    "heading": ("discrete", (*SHIPPED_RECIPE, *ONE_STEP_BUDGET), True),
    "motor": ("discrete", (*SHIPPED_RECIPE, *ONE_STEP_BUDGET, "--motor-state"), False),
    "rollout": ("discrete", (*SHIPPED_RECIPE, "--rollout-steps", "50", "--window-stride", "20",
                             "--epochs", "5", "--patience", "3"), True),
    "plain": ("discrete", ONE_STEP_BUDGET, True),
    "residual_physics": ("residual_physics", ONE_STEP_BUDGET, False),
    "continuous": ("continuous", ONE_STEP_BUDGET, False),
    "lstm": ("lstm", (*LSTM_RECIPE, "--epochs", "2", "--patience", "2"), False),
    # second round (docs: "Second round")
    "quat_raw": ("discrete", (*SHIPPED_RECIPE, *ONE_STEP_BUDGET, "--quaternion-output", "raw"), False),
    "heading_long": ("discrete", (*SHIPPED_RECIPE, *LONGER_BUDGET), True),
    "residual_physics_long": ("residual_physics", LONGER_BUDGET, False),
    "lstm_long": ("lstm", (*LSTM_RECIPE, "--epochs", "50", "--patience", "5"), False),
    "history": ("history_mlp", ("--history", "5", *ONE_STEP_BUDGET), False),
}
# name -> (member candidate, seed of the draw -> the members' seeds): built, not trained
# (almpc.models.ensemble.merge_discrete), flyable as one network.
ENSEMBLES = {"ensemble": ("heading", {0: (0, 1), 1: (2, 3)})}

# The order the work is done in, each round over every fold before the next: both seeds of the two
# flyable candidates (the rule's choice; the references in "s0"), the motor-state candidate and the
# continuous baseline, then the other baselines (so that a study cut short by its budget has whole
# rounds). (tag, seed, models).
ROUNDS = (("s0", 0, ("heading", "rollout")), ("s1", 1, ("heading", "rollout")),
          ("m0", 0, ("motor", "continuous")), ("m1", 1, ("motor",)),
          ("b0", 0, ("plain", "residual_physics", "lstm")),
          # second round: the longer budgets first (they take the most time), then the new candidates
          ("L0", 0, ("heading_long", "residual_physics_long", "lstm_long")),
          ("h2", 2, ("heading",)), ("h3", 3, ("heading",)),
          ("q0", 0, ("quat_raw",)), ("q1", 1, ("quat_raw",)),
          ("e0", 0, ("ensemble",)), ("e1", 1, ("ensemble",)),
          ("H0", 0, ("history",)), ("H1", 1, ("history",)),
          ("L1", 1, ("lstm_long",)))  # a second seed of the best baseline in w
IDENTIFY = ("--refine-horizon", "0", "--delays", "0.04", "--time-constants", "0,0.03",
            "--max-samples", "20000")
START_EVERY = 10  # every 10th window start (all rows: the benchmark's metric; see docs)
HORIZONS = ("0.1", "0.5")
# the pooled RMSE's horizons (1.0 s: the MPC's horizon; the NanoBench metric stops at 0.5 s)
RMSE_HORIZONS = (0.1, 0.5, 1.0)
NORMS = ("p_error_norm", "v_error_norm", "w_error_norm", "attitude_error_rad")


def _train(name: str, seed: int, fold: Path, train_dir: Path, identified: Path, log) -> Path:
    path = fold / f"{name}_s{seed}.npz"
    if name in ENSEMBLES:
        member, draws = ENSEMBLES[name]
        members = [_train(member, s, fold, train_dir, identified, log) for s in draws[seed]]
        if not path.is_file():
            almpc("ensemble", *map(str, members), "--out", str(path), log=log)
        return path
    kind, options, _ = CANDIDATES[name]
    if path.is_file():
        return path
    resume = ("--resume",) if path.with_name(path.name + ".ckpt").is_file() else ()
    almpc("train", "--data", str(train_dir), *COMMON, "--kind", kind, "--out", str(path), "--seed", str(seed),
          "--input-map", str(identified), *options, *resume, "--force", log=log)
    return path


def _predictor(name: str, path: Path):
    from almpc.evaluation.prediction import learned_predictor
    from almpc.models.files import load_model

    kind = "discrete" if name in ENSEMBLES else CANDIDATES[name][0]
    return learned_predictor(load_model(path, vehicle="crazyflie", kind=kind), kind, name)


def _nanobench_result(predictors: dict, flights: list, seed: int) -> dict:
    """The NanoBench metric of the round's models (windows from every :data:`START_EVERY`-th row)."""
    from almpc.evaluation.error_norms import evaluate_error_norms

    ev = evaluate_error_norms(predictors, flights, 50, step_s=0.01, start_every=START_EVERY)
    pooled = ev.pooled()
    return {"seed": seed, "flights": len(flights), "start_every": START_EVERY, "skipped": ev.skipped,
            "models": {m: {h: pooled[m][h] for h in HORIZONS} for m in pooled}}


def _rmse_result(predictors: dict, flights: list, seed: int) -> dict:
    """The project's pooled RMSE (windows every 0.1 s) of the round's models at :data:`RMSE_HORIZONS`."""
    from almpc.evaluation.tables import evaluate

    ev = evaluate(predictors, flights, RMSE_HORIZONS, stride_s=0.1, step_s=0.01)
    keep = ("v_rmse", "w_rmse", "windows", "diverged", "windows_total")
    pooled = {m: {h: {k: s[k] for k in keep} for h, s in hs.items()} for m, hs in ev.pooled().items()}
    return {"seed": seed, "flights": len(flights), "stride_s": 0.1, "skipped": ev.skipped, "models": pooled}


# a round's evaluations: (file prefix, what the log calls it, the result's function)
EVALUATIONS = (("eval", "evaluated", _nanobench_result), ("rmse", "pooled RMSE", _rmse_result))


def _evaluate(tag: str, seed: int, names, fold: Path, held_out, identified: Path, log) -> None:
    """The round's evaluations that are not written yet (``fold/<prefix>_<tag>.json``), the models loaded
    once for all of them; ``held_out()`` gives the held-out family's flights (loaded only if needed)."""
    missing = [e for e in EVALUATIONS if not (fold / f"{e[0]}_{tag}.json").is_file()]
    if not missing:
        return
    predictors = {n: _predictor(n, fold / f"{n}_s{seed}.npz") for n in names} | _references(tag, identified)
    flights = held_out()
    for prefix, label, result_of in missing:
        t0 = time.perf_counter()
        result = result_of(predictors, flights, seed)
        (fold / f"{prefix}_{tag}.json").write_text(dumps_strict(result, indent=1))
        log(f"  {label} {fold.name} {tag}: {len(predictors)} models, {time.perf_counter() - t0:.0f} s")


def _references(tag: str, identified: Path) -> dict:
    """The fold's reference predictors, evaluated once (with the first round, ``s0``)."""
    from almpc.evaluation.prediction import ConstantVelocityPredictor, IdentifiedPhysicsPredictor
    from almpc.learning.identification import load_identified

    if tag != "s0":
        return {}
    return {"physics_identified": IdentifiedPhysicsPredictor(load_identified(identified)),
            "constant_velocity": ConstantVelocityPredictor()}


def run(data: Path, out: Path, families: list[str] | None, log, rounds: list[str] | None = None) -> bool:
    """One pass over every fold (``rounds``: only the rounds of these tags); True when every output exists."""
    from almpc.data.flightlog import write_dataset
    from almpc.evaluation.data import load_evaluation_data, select_groups

    fams = families_in(data)
    chosen = families or sorted(fams)
    flights = {}

    def loaded():
        if not flights:
            flights["all"] = load_evaluation_data(data, "crazyflie").flights
        return flights["all"]

    known = [r[0] for r in ROUNDS]
    unknown = sorted(set(rounds or ()) - set(known))
    if unknown:
        raise ValueError(f"--rounds: {unknown} not among the rounds {known}")
    for tag, seed, names in (r for r in ROUNDS if rounds is None or r[0] in rounds):
        for family in chosen:
            fold = out / family
            link_folder(fold / "train_data", [c for f, cs in fams.items() if f != family for c in cs])
            # The same cleaned flights as a Parquet dataset: each `almpc train` then loads in seconds
            # instead of re-parsing and re-cleaning the CSVs (most of a short training's time).
            train_data = fold / "train_data.parquet"
            if not train_data.is_file():
                held_out = select_groups(loaded(), [family])
                others = [f for f in loaded() if f not in held_out]
                write_dataset(train_data, others, dt=0.01, seed=None,
                              command=f"lofo_rule: the clean flights of {data} but family {family}")
            identified = fold / "physics_identified.json"
            if not identified.is_file():
                almpc("identify", "--data", str(train_data), "--vehicle", "crazyflie", "--out",
                      str(identified), *IDENTIFY, log=log)
            for name in names:
                _train(name, seed, fold, train_data, identified, log)
            _evaluate(tag, seed, names, fold, lambda f=family: select_groups(loaded(), [f]), identified, log)
    return True


def summary(out: Path) -> dict:
    """Per model: every quantity per fold and seed, the fold mean per seed, the mean and spread over
    seeds, and the rule's score (the mean ratio to physics_identified over v, w at 0.1 and 0.5 s,
    each fold weighted equally). Quantities: the NanoBench norms (:data:`NORMS`) at
    :data:`HORIZONS` (``"v_error_norm@0.5"``), their ratios to the references, the diverged windows,
    and where evaluated the pooled RMSE at :data:`RMSE_HORIZONS` (``"w_rmse@1.0"``)."""
    folds = sorted(p.parent.name for p in out.glob("*/eval_s0.json"))
    rows: dict = {}
    for fold in folds:
        ref = json.loads((out / fold / "eval_s0.json").read_text())["models"]
        for ev_path in sorted((out / fold).glob("eval_*.json")):
            ev = json.loads(ev_path.read_text())
            for model, hs in ev["models"].items():
                r = rows.setdefault(model, {}).setdefault(ev["seed"], {})
                ratios = []
                for h in HORIZONS:
                    for q in NORMS:
                        r.setdefault(f"{q}@{h}", {})[fold] = hs[h][q]
                    for q in ("v_error_norm", "w_error_norm"):
                        ratios.append(hs[h][q] / ref["physics_identified"][h][q])
                        for other in (o for o in ("physics_identified", "constant_velocity") if o in ref):
                            r.setdefault(f"{q[0]}_ratio_{other}@{h}", {})[fold] = hs[h][q] / ref[other][h][q]
                    r.setdefault(f"diverged@{h}", {})[fold] = hs[h]["diverged"]
                r.setdefault("score", {})[fold] = float(np.mean(ratios))
        for ev_path in sorted((out / fold).glob("rmse_*.json")):
            ev = json.loads(ev_path.read_text())
            for model, hs in ev["models"].items():
                r = rows.setdefault(model, {}).setdefault(ev["seed"], {})
                for h, s in hs.items():
                    for q in ("v_rmse", "w_rmse", "diverged"):
                        r.setdefault(f"{'rmse_diverged' if q == 'diverged' else q}@{h}", {})[fold] = s[q]
    table = {}
    for model, seeds in rows.items():
        # only the folds every seed of the model has (a study cut short may lack some)
        common = sorted(set.intersection(*(set(d.get("score", {})) for d in seeds.values())))
        keys = sorted(set.intersection(*(set(d) for d in seeds.values())))
        per_seed = {s: {k: (float(np.mean([d[k][f] for f in common])) if all(f in d[k] for f in common)
                            else float("nan")) for k in keys}
                    for s, d in seeds.items()}
        table[model] = {k: {"mean": float(np.mean([p[k] for p in per_seed.values()])),
                            "std_over_seeds": float(np.std([p[k] for p in per_seed.values()])),
                            "seeds": {str(s): p[k] for s, p in per_seed.items()}} for k in keys}
        table[model]["per_fold"] = {str(s): d for s, d in seeds.items()}
        table[model]["folds"] = common
        table[model]["flies"] = model in ENSEMBLES or (CANDIDATES[model][2] if model in CANDIDATES else False)
    return {"folds": folds, "models": table}


def markdown(result: dict) -> str:
    """The rule's table (v, w at 0.1 and 0.5 s, the score), then every quantity of every model."""
    cols = [f"{q}@{h}" for h in HORIZONS for q in ("v_error_norm", "w_error_norm")]
    names = [c.replace("_error_norm", "").replace("@", " ") + " s" for c in cols]
    head = "| model | seeds | folds | " + " | ".join(names)
    lines = [head + " | score (ratio to identified) |", "|" + "---|" * (4 + len(cols))]
    models = result["models"]
    order = sorted((m for m in models if "score" in models[m]), key=lambda m: models[m]["score"]["mean"])
    for m in order:
        r = models[m]
        cells = [f"{r[c]['mean']:.4f} ± {r[c]['std_over_seeds']:.4f}" for c in cols]
        lines.append(f"| {m} | {len(r['score']['seeds'])} | {len(r['folds'])} | " + " | ".join(cells)
                     + f" | {r['score']['mean']:.4f} ± {r['score']['std_over_seeds']:.4f} |")
    full = [f"{q}@{h}" for h in HORIZONS for q in NORMS] + [
        f"{q}@{h}" for h in map(str, RMSE_HORIZONS) for q in ("v_rmse", "w_rmse")]
    lines += ["", "Every quantity (fold mean, mean over seeds; NanoBench norms p [m], v [m/s], w [rad/s], "
              "attitude [rad]; pooled RMSE v, w; 'n/a' where not evaluated):", "",
              "| model | flies | " + " | ".join(full) + " |", "|" + "---|" * (2 + len(full))]
    for m in order:
        r = models[m]
        cells = [f"{r[c]['mean']:.4g}" if c in r and np.isfinite(r[c]["mean"]) else "n/a" for c in full]
        lines.append(f"| {m} | {'yes' if r['flies'] else 'no'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m almpc.evaluation.lofo_rule", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="NanoBench directory")
    p.add_argument("--out", type=Path, required=True, help="output folder (resumable)")
    p.add_argument("--families", default=None, help="only these held-out families (comma-separated)")
    p.add_argument("--rounds", default=None, help="only these rounds, by tag (comma-separated; see ROUNDS)")
    p.add_argument("--summary", action="store_true", help="write summary.json and table.md from what exists")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)
        with (args.out / "log.txt").open("a") as fh:
            fh.write(f"{time.strftime('%H:%M:%S')} {msg}\n")

    if args.summary:
        result = summary(args.out)
        (args.out / "summary.json").write_text(dumps_strict(result, indent=1))
        (args.out / "table.md").write_text(markdown(result) + "\n")
        print(markdown(result))
        return 0
    families = [f.strip() for f in args.families.split(",")] if args.families else None
    rounds = [r.strip() for r in args.rounds.split(",")] if args.rounds else None
    run(args.data, args.out, families, log, rounds)
    print("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
