"""Design studies of the learned model, reproducible from the command line.

``python -m almpc.experiments.studies.output_form [--data PATH --vehicle NAME] [--epochs N] [--json]`` trains,
on the same flights and the same budget, the discrete model with a residual output, with a
direct output, and the continuous-time baseline, and reports for each the one-step error and
the open-loop rollout error at a few horizons on held-out flights. Without ``--data`` it uses
synthetic nominal-model flights (:mod:`almpc.learning.synthetic`) with estimator-like noise.
The numbers in docs/models.md come from this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from almpc.geometry import quaternion as qt
from almpc.learning import datasets
from almpc.learning.metrics import component_rmse
from almpc.learning.offline import TrainConfig, one_step_errors, train
from almpc.systems.state import Q

VARIANTS = {
    "discrete_residual": {"kind": "discrete", "residual": True},
    "discrete_direct": {"kind": "discrete", "residual": False},
    "continuous": {"kind": "continuous"},
}


def rollout_errors(model, flights, dt: float, horizon_steps: int, max_windows: int = 4000,
                   rng: np.random.Generator | None = None) -> dict:
    """RMSE after ``horizon_steps`` open-loop steps: position [m], velocity [m/s] (component RMSEs,
    :mod:`almpc.learning.metrics`), attitude angle [deg]."""
    X, U = datasets.transition_windows(flights, dt, horizon_steps)
    if X.shape[0] > max_windows:
        rng = np.random.default_rng(0) if rng is None else rng
        keep = np.sort(rng.choice(X.shape[0], max_windows, replace=False))
        X, U = X[keep], U[keep]
    x = X[:, 0]
    for k in range(horizon_steps):
        x = model.step(x, U[:, k])
    true = X[:, -1]
    angle = np.linalg.norm(qt.boxminus(x[:, Q], true[:, Q]), axis=-1)
    return {
        "p_rmse": component_rmse(x[:, 0:3], true[:, 0:3]),
        "v_rmse": component_rmse(x[:, 3:6], true[:, 3:6]),
        "attitude_rmse_deg": float(np.degrees(np.sqrt(np.mean(angle**2)))),
        "windows": int(X.shape[0]),
    }


def compare_variants(train_flights, val_flights, *, dt: float, vehicle: str, input_kind: str,
                     base: TrainConfig, horizons_s=(0.1, 0.5), variants=None, log=None) -> dict:
    """Train each variant with the same data and budget; return its metrics by name."""
    results = {}
    for name, changes in (variants or VARIANTS).items():
        config = dataclasses.replace(base, **changes)
        t0 = time.perf_counter()
        res = train(train_flights, val_flights, config, dt=dt, vehicle=vehicle, input_kind=input_kind)
        entry = {
            "epochs_run": res.metrics["epochs_run"],
            "best_epoch": res.metrics["best_epoch"],
            "wall_s": time.perf_counter() - t0,
            "one_step": one_step_errors(res.model, val_flights, dt),
        }
        for h in horizons_s:
            entry[f"rollout_{h:g}s"] = rollout_errors(res.model, val_flights, dt, max(1, int(round(h / dt))))
        results[name] = entry
        if log:
            log(f"{name}: {json.dumps(entry)}")
    return results


def run_output_form(flights, *, vehicle: str, dt: float | None = None, seed: int = 0, epochs: int = 100,
                    patience: int = 30, val_fraction: float = 0.2, val_filter: str | None = None,
                    variants=None, log=None) -> dict:
    """What ``python -m almpc.experiments.studies.output_form --json`` prints, from loaded ``flights``:
    split by whole flights as ``almpc train`` does (``seed``), train ``variants`` (default all of
    :data:`VARIANTS`; each trains alone, so a subset gives the same entries) with one budget ->
    ``{"dt", "train_flights", "val_flights", "results": {variant: compare_variants' entry}}``.
    ``dt`` None: the data's median sample period, rounded to 1 us."""
    dt = dt or round(float(np.median([f.dt for f in flights])), 6)
    train_f, val_f = datasets.split_flights(flights, val_fraction=val_fraction, val_filter=val_filter,
                                            rng=seed)
    base = TrainConfig(epochs=epochs, patience=patience, seed=seed)
    results = compare_variants(train_f, val_f, dt=dt, vehicle=vehicle, input_kind=flights[0].input_kind,
                               base=base, variants=variants, log=log)
    return {"dt": dt, "train_flights": len(train_f), "val_flights": len(val_f), "results": results}


def markdown(results: dict, horizons_s=(0.1, 0.5)) -> str:
    head = "| variant | epochs | 1-step v [m/s] | 1-step w [rad/s] | 1-step att [deg] |"
    sep = "|---|---|---|---|---|"
    for h in horizons_s:
        head += f" {h:g} s p [m] | {h:g} s v [m/s] | {h:g} s att [deg] |"
        sep += "---|---|---|"
    lines = [head, sep]
    for name, r in results.items():
        s = r["one_step"]
        row = (f"| {name} | {r['epochs_run']} | {s['v_rmse']:.4g} | {s['w_rmse']:.4g} | "
               f"{s['attitude_rmse_deg']:.4g} |")
        for h in horizons_s:
            e = r[f"rollout_{h:g}s"]
            row += f" {e['p_rmse']:.4g} | {e['v_rmse']:.4g} | {e['attitude_rmse_deg']:.4g} |"
        lines.append(row)
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m almpc.experiments.studies.output_form",
                                     description=__doc__)
    parser.add_argument("--data", default=None, help="dataset (load_flights); default: synthetic")
    parser.add_argument("--vehicle", default="paper250")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--patience", type=int, default=30)
    parser.add_argument("--dt", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-filter", default=None)
    parser.add_argument("--val-fraction", type=float, default=0.2)
    parser.add_argument("--noise", type=float, default=0.01, help="synthetic: v/w estimate noise std")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    import torch

    from almpc.systems.vehicles import get_vehicle

    torch.set_num_threads(1)
    vehicle = get_vehicle(args.vehicle)
    if args.data:
        from almpc.data.sources import load_flights

        flights, _ = load_flights(args.data, vehicle)
    else:
        from almpc.learning.synthetic import synthetic_flights

        flights = synthetic_flights(vehicle, np.random.default_rng(args.seed), n_flights=20, duration=30.0,
                                    state_noise_std=args.noise)
    done = run_output_form(flights, vehicle=vehicle.name, dt=args.dt, seed=args.seed, epochs=args.epochs,
                           patience=args.patience, val_fraction=args.val_fraction, val_filter=args.val_filter,
                           log=lambda s: print(s, file=sys.stderr))
    if args.json:
        print(json.dumps({"data": args.data or f"synthetic(noise={args.noise})", **done}))
    else:
        print(markdown(done["results"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
