"""Table IV on real flights: the learned discrete-time model against the continuous-time baseline
and the nominal physics model on the NanoBench Crazyflie flights (``shared/data/nanobench``), with
the project's evaluation (:func:`almpc.evaluation.evaluate`, the same harness as ``almpc
evaluate-prediction``): v [m/s] and w [rad/s] pooled component RMSE of open-loop rollouts with the
logged inputs, windows every 0.1 s, per trajectory family and pooled, at each horizon; and the
rollouts of the three models against one real flight (the figure).

The paper's Table IV is on its own quadrotor's flights (six trajectories: ellipse ... transposed
parabola) and NanoBench's families differ (circle, figure eight, helix, linear ramp, oval, trefoil),
so the paper's numbers stand beside ours, not cell for cell; the claims are the paper's statements:
the discrete model is the better one per trajectory and quantity (11 of its 12 cells) and by up to
50 %. One call task per run (the evaluation is deterministic: one seed); its hash holds the bytes
of every CSV and metadata file it reads and of the model files.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from almpc.io import number_or_nan

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "nanobench"
VEHICLE = "crazyflie"
MODELS = ("discrete", "continuous", "physics")
ROLLOUT_SECONDS = 10.0  # the figure's stretch of the flight [s]
ROLLOUT_HORIZON = 0.5  # [s] back-to-back windows of the figure


def data_dir(params: dict) -> Path:
    """``params["data"]`` or the checkout's ``../shared/data/nanobench``."""
    return Path(params.get("data") or DATA)


def nanobench_files(data: Path, per_family: int | None) -> list[str]:
    """The CSV files evaluated: every one (``per_family`` None) or the first ``per_family`` of each
    family (sorted by name; the family as the NanoBench loader reads it)."""
    from almpc.evaluation.lofo import families_in

    if not data.is_dir():
        raise FileNotFoundError(
            f"data: no NanoBench directory at {data} (set the section's params "
            "'data' or put the flights at ../shared/data/nanobench)"
        )
    fams = families_in(data)
    if not fams:
        raise ValueError(f"data: no NanoBench CSV files in {data}")
    return [
        str(p) for fam in sorted(fams) for p in (fams[fam] if per_family is None else fams[fam][:per_family])
    ]


def hashed_files(csvs: list[str]) -> tuple[str, ...]:
    """The files whose bytes enter the task's hash: each CSV, its metadata and the model files."""
    from almpc.reproduce.table_iv import model_files

    meta = [str(Path(c).with_name(Path(c).stem + "_metadata.yaml")) for c in csvs]
    return tuple(csvs) + tuple(m for m in meta if Path(m).is_file()) + model_files(VEHICLE)


def predictors(vehicle) -> dict:
    """The shipped discrete and continuous models and the nominal physics (battery compensated, as
    ``almpc evaluate-prediction``'s default)."""
    from almpc.evaluation.prediction import ContinuousModelPredictor, DiscreteModelPredictor, PhysicsPredictor
    from almpc.models import shipped_model

    return {
        "discrete": DiscreteModelPredictor(shipped_model(vehicle.name, "discrete"), name="discrete"),
        "continuous": ContinuousModelPredictor(shipped_model(vehicle.name, "continuous"), name="continuous"),
        "physics": PhysicsPredictor(vehicle, battery_compensation=True),
    }


def evaluate_real(files: list[str], horizons: list[float], stride_s: float = 0.1) -> dict:
    """(on a worker) Load ``files`` (NanoBench CSVs, via a folder of links), evaluate the three
    models -> ``{"per_group", "pooled", "skipped", "flights", "cleaning_report", "rollout"}``."""
    from almpc.evaluation.data import load_evaluation_data
    from almpc.evaluation.lofo import link_folder
    from almpc.evaluation.tables import evaluate
    from almpc.systems.vehicles import get_vehicle

    vehicle = get_vehicle(VEHICLE)
    with tempfile.TemporaryDirectory() as tmp:
        data = load_evaluation_data(link_folder(Path(tmp) / "data", [Path(f) for f in files]), vehicle.name)
    models = predictors(vehicle)
    ev = evaluate(models, data.flights, horizons, stride_s=stride_s)
    return {
        "per_group": ev.per_group(),
        "pooled": ev.pooled(),
        "skipped": ev.skipped,
        "flights": len(data.flights),
        "flight_names": [f.name for f in data.flights],
        "cleaning_report": data.cleaning_report,
        "rollout": rollout_series(models, data.flights[0]),
    }


def rollout_series(
    models: dict, flight, seconds: float = ROLLOUT_SECONDS, horizon: float = ROLLOUT_HORIZON
) -> dict:
    """The figure's data: the logged v, w of ``flight``'s first ``seconds`` and each model's
    back-to-back open-loop rollouts of ``horizon`` seconds from the logged state (lists, JSON)."""
    from almpc.evaluation.prediction import bind_step
    from almpc.evaluation.rollout import horizon_steps, rollout, window_starts

    n = int(np.searchsorted(flight.t, flight.t[0] + seconds))
    t, x = flight.t[:n], flight.x[:n]
    out = {
        "flight": flight.name,
        "horizon_s": horizon,
        "t": (t - t[0]).tolist(),
        "v": x[:, 3:6].tolist(),
        "w": x[:, 10:13].tolist(),
        "models": {},
    }
    for name, predictor in models.items():
        bound, every = bind_step(predictor, flight.dt)
        u = np.asarray(bound.inputs(flight), float)[:n]
        H = horizon_steps(horizon, every * flight.dt)
        starts = window_starts(t, x, u, flight.dt, H * every, H * every)
        pred = (
            rollout(bound, x, u, starts, H, compare_every=every, step_every=every)
            if starts.size
            else np.zeros((0, H + 1, 13))
        )
        idx = starts[:, None] + every * np.arange(H + 1)
        out["models"][name] = [
            {"t": (t[i] - t[0]).tolist(), "v": p[:, 3:6].tolist(), "w": p[:, 10:13].tolist()}
            for i, p in zip(idx, pred, strict=True)
        ]
    return out


def run_real(cfg, engine, log: list) -> list[dict]:
    """The section's one call task -> rows per (family or "pooled", model): v / w RMSE per horizon."""
    params = cfg.params
    files = nanobench_files(data_dir(params), params.get("per_family"))
    horizons = [float(h) for h in params.get("horizons", (0.1, 0.5))]
    result = engine.call(
        "almpc.reproduce.real_flights:evaluate_real",
        {"files": files, "horizons": horizons},
        files=hashed_files(files),
        label=f"table IV real flights ({len(files)} files)",
    )
    log.append(
        {
            "label": "table_iv_real",
            "controller": "",
            "scenario": "",
            "reference": "",
            "options": {},
            "result": result,
        }
    )
    groups = {**result["per_group"], "pooled": result["pooled"]}
    rows = []
    for group, by_model in groups.items():
        for model in MODELS:
            row = {
                "reference": group,
                "variant": model,
                "status": "completed",
                "crashed": False,
                "crash_reason": "",
            }
            for h, s in by_model.get(model, {}).items():
                row[f"v_rmse_{h}s"] = number_or_nan(s.get("v_rmse"))
                row[f"w_rmse_{h}s"] = number_or_nan(s.get("w_rmse"))
                row[f"diverged_{h}s"] = int(s.get("diverged", 0) or 0)
            rows.append(row)
    return rows




def command(cfg) -> str:
    data = data_dir(cfg.params)
    per = cfg.params.get("per_family")
    sub = f" (the first {per} CSV file(s) of each family)" if per else ""
    h = ",".join(f"{float(v):g}" for v in cfg.params.get("horizons", (0.1, 0.5)))
    return (
        f"almpc evaluate-prediction --vehicle crazyflie --data {data} --horizons {h} "
        f"--physics-identified none --json{sub}"
    )
