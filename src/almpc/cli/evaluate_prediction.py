"""``almpc evaluate-prediction``: one-step and open-loop prediction errors (the paper's Table IV).

Compares the learned discrete-time model, the continuous-time baseline (RK4), the nominal physics
model, the physics model with identified parameters (``physics_identified``: from
``--physics-identified FILE``, by default the shipped ``<vehicle>_physics_identified.json`` written
by ``almpc identify`` on training flights) and a constant-velocity baseline on every flight in
``--data`` (a NanoBench directory or an almpc Parquet dataset). From each window start (every
``--stride`` seconds) each model rolls ``H`` seconds open loop with the logged inputs; ``v`` and
``w`` are compared with the log.

Output: a table per trajectory (mean +- std of window RMSE, and pooled RMSE), or with ``--json``
exactly one JSON object on stdout:

    {"models": {"discrete" | "continuous" | "physics" | "physics_identified" | "constant_velocity":
                   {"0.1": {"v_rmse": m/s, "w_rmse": rad/s, ...}, ...}},
     "missing": {model: reason}, "per_flight": [...], "per_group": {...}, "wins": {"0.1": {...}},
     "cleaning_report": {...}, "vehicle", "data", "horizons", "model_files", "definition", ...}

With ``--metric nanobench`` (the NanoBench benchmark's Task 1 metric; ``both`` puts it under
``"nanobench"`` beside the RMSE) ``models`` holds instead, for h = 1..50 evaluation steps (10 ms on
NanoBench; windows start at every row of each flight, never across files):

    {"models": {model: {"0.01" .. "0.1" .. "0.5": {"p_error_norm": m, "v_error_norm": m/s,
                "w_error_norm": rad/s, "attitude_error_rad": rad, "windows", "diverged", ...}}}}

the mean over windows of the error's Euclidean norm at step h (the attitude: the geodesic angle).
``v_rmse`` / ``w_rmse`` are pooled over all flights: sqrt of the mean squared error over every
compared sample and the 3 components (the component RMSE = RMS error norm / sqrt 3, the paper's).
A window whose prediction is non-finite or passes |v| > 100 m/s or |w| > 100 rad/s is counted as
``diverged`` (per model and horizon, ``windows_total = windows + diverged``) and left out of the
statistics; the tables then read "diverged in k of n windows", and ``diverged_windows`` names
each one (RMSE: ``{model: {horizon: [{"flight", "group", "start_row", "start_s"}]}}``; NanoBench
metric: ``{model: [{..., "diverged_at_s"}]}``), the first few also on stderr. ``wins`` (discrete against
continuous) compares only the windows where both are finite and says how many. Progress and
warnings go to stderr. Exit code 0 when at least one model was evaluated on at least one window,
1 otherwise, 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from almpc.io import dumps_strict

LEARNED_KINDS = ("discrete", "continuous")  # shipped: evaluated by default
# evaluated when --models names them (almpc train --kind)
BASELINE_KINDS = ("residual_physics", "lstm", "history_mlp")
WINDOWS_SHOWN = 5  # diverged windows named on stderr per model (all of them are in the JSON)


def register(sub) -> None:
    p = sub.add_parser("evaluate-prediction", help="prediction errors of the dynamics models (Table IV)",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicle", required=True, help="vehicle name: paper250 | crazyflie")
    p.add_argument("--data", required=True, type=Path,
                   help="NanoBench directory (CSV + metadata) or an almpc .parquet dataset")
    p.add_argument("--models", default=None,
                   help="learned model files, e.g. discrete=FILE,continuous=FILE,residual_physics=FILE,"
                        "lstm=FILE,history_mlp=FILE (default: the shipped discrete and continuous ones; "
                        "with --models, a shipped kind not listed is left out and reported missing)")
    p.add_argument("--horizons", default=None,
                   help="rollout horizons [s], comma-separated (default: one evaluation step, 0.1, 0.5, 1.0;"
                        " the step is the largest model step, 0.01 s at 100 Hz)")
    p.add_argument("--stride", type=float, default=0.1, help="seconds between window starts (default 0.1)")
    p.add_argument("--groups", default=None,
                   help="evaluate only these trajectories / families (comma-separated), e.g. a held-out one")
    p.add_argument("--battery-compensation", action=argparse.BooleanOptionalAction, default=True,
                   help="physics model: scale PWM thrust by vbat/v_ref when the log has vbat (default on)")
    p.add_argument("--physics-substeps", type=int, default=1, help="RK4 substeps of the physics model")
    p.add_argument("--physics-identified", default=None,
                   help="identified physics parameters (JSON of `almpc identify`); default: the shipped "
                        "<vehicle>_physics_identified.json when present; 'none' leaves the model out")
    p.add_argument("--metric", choices=("rmse", "nanobench", "both"), default="rmse",
                   help="rmse: pooled RMSE at --horizons (Table IV, default); nanobench: the NanoBench "
                        "benchmark's mean error norms of p, v, w and attitude at h = 1..50 steps, windows at "
                        "every row (--horizons and --stride do not apply); both: the RMSE in `models`, the "
                        "benchmark's metric in `nanobench`")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", type=Path, default=None, help="also write result.json and table.md here")
    p.add_argument("--force", action="store_true", help="overwrite an earlier result in --out")
    p.add_argument("--plot", action="store_true", help="write rollout PNGs to --out (needs --out)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from almpc.evaluation.data import load_evaluation_data, select_groups
    from almpc.evaluation.tables import evaluation_step
    from almpc.systems.vehicles import get_vehicle

    vehicle = get_vehicle(args.vehicle)
    if args.plot and args.out is None:
        raise ValueError("--plot: needs --out DIR to write the PNGs into")
    if args.plot and args.metric == "nanobench":
        raise ValueError("--plot: draws the RMSE rollouts; use it with --metric rmse or both")
    _parse_models(args.models)  # the arguments fail before the data is read, not after
    if args.horizons:
        _parse_horizons(args.horizons)
    if args.out is not None:
        from almpc.io import check_output_dir

        check_output_dir(args.out, force=args.force, outputs=("result.json", "table.md"))
    data = load_evaluation_data(args.data, vehicle.name)
    flights = select_groups(data.flights, _parse_list(args.groups))
    _warn(args, f"{len(flights)} flights from {args.data}")
    predictors, model_files, missing = build_predictors(vehicle, args)
    for name, reason in missing.items():
        _warn(args, f"warning: {name} model missing: {reason}", force=True)
    step_s = evaluation_step(predictors, flights)
    horizons = _parse_horizons(args.horizons) if args.horizons else [step_s, 0.1, 0.5, 1.0]
    result = {
        "vehicle": vehicle.name,
        "data": str(args.data),
        "data_source": data.source,
        "flights": len(flights),
        "metric": args.metric,
        "evaluation_step_s": step_s,
        "missing": missing,
        "model_files": model_files,
        "physics": {"battery_compensation": bool(args.battery_compensation),
                    "substeps": args.physics_substeps},
        "cleaning_report": data.cleaning_report,
    }
    evaluation, text = None, []
    if args.metric in ("rmse", "both"):
        evaluation, part, lines = _rmse_part(args, predictors, flights, step_s, horizons)
        result |= part
        text += lines
    if args.metric in ("nanobench", "both"):
        part, lines = _nanobench_part(args, predictors, flights, step_s)
        if args.metric == "nanobench":
            result |= part  # `models` is the benchmark's metric
        else:
            result["nanobench"] = part
        text += lines
    evaluated = set(result["models"]) | set(result.get("nanobench", {}).get("models", {}))
    for m in set(predictors) - evaluated:
        reasons = result.get("skipped", {}).get(m, ["no windows"])[:3]
        missing[m] = "no flight could be evaluated: " + "; ".join(reasons)
    if args.out is not None:
        _write_outputs(args, result, evaluation, predictors, flights, text)
    if args.json:
        print(dumps_strict(result, default=_json_default))
    else:
        print("\n".join(text))
        if missing:
            print("missing: " + "; ".join(f"{k}: {v}" for k, v in missing.items()))
    return 0 if evaluated else 1


def _rmse_part(args, predictors: dict, flights: list, step_s: float, horizons: list):
    """Pooled RMSE (Table IV): the Evaluation, its JSON fields and its text lines."""
    from almpc.evaluation.tables import (
        POOLED_DEFINITION,
        evaluate,
        format_table,
        format_wins,
        horizon_key,
        win_counts,
    )

    evaluation = evaluate(predictors, flights, horizons, stride_s=args.stride, step_s=step_s,
                          progress=not args.quiet)
    _warn_skipped(args, evaluation.skipped)
    pooled = evaluation.pooled()
    evaluated = {m: v for m, v in pooled.items() if any(h["windows"] for h in v.values())}
    diverged = evaluation.diverged_windows()
    _warn_diverged(args, pooled, windows=diverged)
    compare = "discrete" in evaluated and "continuous" in evaluated
    wins = {horizon_key(h): win_counts(evaluation, h) for h in horizons} if compare else {}
    part = {"horizons": [horizon_key(h) for h in horizons], "stride_s": args.stride,
            "definition": POOLED_DEFINITION, "models": evaluated, "wins": wins,
            "per_group": evaluation.per_group(), "per_flight": evaluation.per_flight(),
            "skipped": evaluation.skipped, "diverged_windows": diverged}
    lines = [format_table(evaluation)] + [format_wins(evaluation, h) for h in (horizons if compare else ())]
    return evaluation, part, lines


def _nanobench_part(args, predictors: dict, flights: list, step_s: float):
    """The NanoBench metric (:mod:`almpc.evaluation.error_norms`): JSON fields and text lines."""
    from almpc.evaluation.error_norms import (
        DEFINITION,
        NANOBENCH_STEPS,
        TABLE_STEPS,
        evaluate_error_norms,
        format_error_norms,
    )

    ev = evaluate_error_norms(predictors, flights, NANOBENCH_STEPS, step_s=step_s, progress=not args.quiet)
    _warn_skipped(args, ev.skipped)
    pooled = ev.pooled()
    evaluated = {m: v for m, v in pooled.items() if any(h["windows"] for h in v.values())}
    table = {ev.key(h) for h in TABLE_STEPS}
    diverged = ev.diverged_windows()
    _warn_diverged(args, {m: {h: s for h, s in v.items() if h in table} for m, v in pooled.items()},
                   " (nanobench metric)", windows={m: {"any": rows} for m, rows in diverged.items()})
    part = {"horizons": [ev.key(h) for h in range(1, NANOBENCH_STEPS + 1)], "steps": NANOBENCH_STEPS,
            "definition": DEFINITION, "models": evaluated,
            "per_group": ev.per_group(), "per_flight": ev.per_flight(), "skipped": ev.skipped,
            "diverged_windows": diverged}
    return part, [format_error_norms(ev)]


def _warn_skipped(args, skipped: dict) -> None:
    for name, reasons in skipped.items():
        _warn(args, f"warning: {name} skipped on {len(reasons)} flights, e.g. {reasons[0]}", force=True)


def _warn_diverged(args, pooled: dict, what: str = "", windows: dict | None = None) -> None:
    """One warning per model and horizon with diverged windows, then the model's first few windows by
    name (every one is in the JSON's ``diverged_windows``)."""
    for m, by_h in pooled.items():
        for h, s in by_h.items():
            if s["diverged"]:
                _warn(args, f"warning: {m} diverged in {s['diverged']} of {s['windows_total']} windows "
                      f"at {h} s{what}", force=True)
        rows = [r for rows in (windows or {}).get(m, {}).values() for r in rows]
        seen = list({(r["flight"], r["start_row"]): r for r in rows}.values())
        if seen:
            shown = ", ".join(f"{r['flight']} from {r['start_s']:.2f} s" for r in seen[:WINDOWS_SHOWN])
            more = f" and {len(seen) - WINDOWS_SHOWN} more" if len(seen) > WINDOWS_SHOWN else ""
            _warn(args, f"  {m}: diverged windows{what}: {shown}{more} (all in the JSON's diverged_windows)",
                  force=True)


def build_predictors(vehicle, args) -> tuple[dict, dict, dict]:
    """Predictors in Table IV order, the model files used, and the models that are missing (reason)."""
    from almpc.evaluation.prediction import (
        ConstantVelocityPredictor,
        IdentifiedPhysicsPredictor,
        PhysicsPredictor,
        learned_predictor,
    )
    from almpc.models.files import load_model

    files = _parse_models(args.models)
    predictors, model_files, missing = {}, {}, {}
    for kind in LEARNED_KINDS:
        try:
            model, path = _load_learned(vehicle, kind, files)
        except (FileNotFoundError, ValueError) as err:
            missing[kind] = str(err)
            model_files[kind] = None
            continue
        model_files[kind] = str(path)
        predictors[kind] = learned_predictor(model, kind, kind)
    for kind in (k for k in BASELINE_KINDS if k in files):
        model = load_model(files[kind], vehicle=vehicle.name, kind=kind)
        model_files[kind] = files[kind]
        predictors[kind] = learned_predictor(model, kind, kind)
    predictors["physics"] = PhysicsPredictor(vehicle, substeps=args.physics_substeps,
                                             battery_compensation=args.battery_compensation)
    try:
        identified, path = _load_identified(vehicle, getattr(args, "physics_identified", None))
    except (FileNotFoundError, ValueError) as err:
        missing["physics_identified"] = str(err)
        model_files["physics_identified"] = None
    else:
        predictors["physics_identified"] = IdentifiedPhysicsPredictor(identified,
                                                                      substeps=args.physics_substeps)
        model_files["physics_identified"] = str(path)
    predictors["constant_velocity"] = ConstantVelocityPredictor()
    return predictors, model_files, missing


def _load_learned(vehicle, kind: str, files: dict):
    from almpc.models import shipped_model, shipped_model_path
    from almpc.models.files import load_model

    if files:
        if kind not in files:
            raise FileNotFoundError(f"not given in --models ({', '.join(sorted(files))} were)")
        return load_model(files[kind], vehicle=vehicle.name, kind=kind), files[kind]
    return shipped_model(vehicle.name, kind), shipped_model_path(vehicle.name, kind)


def shipped_identified_path(vehicle_name: str) -> Path:
    """``almpc/assets/models/<vehicle>_physics_identified.json`` (whether or not it exists)."""
    from almpc.models import SHIPPED_DIR

    return SHIPPED_DIR / f"{vehicle_name}_physics_identified.json"


def _load_identified(vehicle, option: str | None):
    """The identified physics model of ``--physics-identified`` (or the shipped one) and its path."""
    from almpc.learning.identification import load_identified

    if option is not None and option.lower() == "none":
        raise ValueError("left out (--physics-identified none)")
    path = Path(option) if option is not None else shipped_identified_path(vehicle.name)
    if option is None and not path.is_file():
        raise FileNotFoundError(f"no identified parameters shipped for {vehicle.name!r} (expected {path}); "
                                "make them with `almpc identify` and pass --physics-identified FILE")
    model = load_identified(path)
    if model.base_vehicle.name != vehicle.name:
        raise ValueError(f"{path} was identified for vehicle {model.base_vehicle.name!r}, "
                         f"not {vehicle.name!r}")
    return model, path


def _write_outputs(args, result: dict, evaluation, predictors: dict, flights: list, text: list) -> None:
    """``result.json``, ``table.md`` (Markdown RMSE tables and the NanoBench text table) and the plots."""
    from almpc.evaluation.tables import format_markdown, format_wins

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "result.json").write_text(dumps_strict(result, indent=1, default=_json_default))
    md = [f"# Prediction errors: {result['vehicle']}, {result['data']}", ""]
    for h in evaluation.horizons if evaluation is not None else ():
        md += [f"## Horizon {h} s (v [m/s], w [rad/s]: mean +- std over windows)", "",
               format_markdown(evaluation, h), ""]
        if result["wins"]:
            md += [format_wins(evaluation, h), ""]
    if args.metric != "rmse":
        md += ["## NanoBench metric", "", "```", text[-1], "```", ""]
    (args.out / "table.md").write_text("\n".join(md))
    if args.plot:
        from almpc.evaluation.plots import plot_rollouts

        for path in plot_rollouts(predictors, flights, args.out, horizon=max(evaluation.horizons)):
            _warn(args, f"wrote {path}")


# --- parsing ------------------------------------------------------------------------------------
def _parse_horizons(text: str) -> list[float]:
    try:
        hs = [float(h) for h in _parse_list(text)]
    except ValueError:
        raise ValueError(f"--horizons: expected comma-separated seconds, got {text!r}") from None
    if not hs or any(not h > 0 for h in hs):
        raise ValueError(f"--horizons: expected positive seconds, got {text!r}")
    return hs


def _parse_models(text: str | None) -> dict:
    files = {}
    for item in _parse_list(text) or []:
        kind, sep, path = item.partition("=")
        if not sep or kind not in LEARNED_KINDS + BASELINE_KINDS or not path:
            raise ValueError(f"--models: expected KIND=FILE,... with KIND one of "
                             f"{', '.join(LEARNED_KINDS + BASELINE_KINDS)}, got {item!r}")
        files[kind] = path
    return files


def _parse_list(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [s.strip() for s in text.split(",") if s.strip()]


def _warn(args, message: str, force: bool = False) -> None:
    if force or not args.quiet:
        print(message, file=sys.stderr)


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)
