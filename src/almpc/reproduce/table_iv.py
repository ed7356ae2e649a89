"""Table IV in simulation: the six test trajectories flown by the geometric controller
(:mod:`almpc.experiments.sim_test_flights`'s setups, one flight task each), then
``almpc evaluate-prediction`` on them (one call task, the model files' bytes in its hash), and the
peak accelerations of each flight.

The paper's Table IV is on real flights (NanoBench); these are simulated flights of the same
trajectories, so the peak accelerations are comparable and the RMSE columns show the ordering
(discrete vs continuous-time model), not the same numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from almpc.io import number_or_nan

HORIZON = "0.1"  # [s] the horizon whose RMSE the section's rows and claims use
HORIZONS = "0.1,0.5"
# Table IV: trajectory -> (vdot_max [m/s^2], wdot_max [rad/s^2], v RMSE continuous, v RMSE discrete,
# w RMSE continuous, w RMSE discrete), the RMSEs as (mean, std)
TABLE_IV = {
    "ellipse": (5.89, 7.34, (0.097, 0.01), (0.078, 0.01), (0.194, 0.03), (0.089, 0.02)),
    "warped_ellipse": (9.99, 12.76, (0.122, 0.01), (0.109, 0.01), (0.215, 0.07), (0.137, 0.03)),
    "lemniscate": (13.14, 31.98, (0.129, 0.04), (0.111, 0.05), (0.287, 0.14), (0.140, 0.09)),
    "extended_lemniscate": (7.76, 27.95, (0.099, 0.04), (0.064, 0.03), (0.170, 0.13), (0.102, 0.03)),
    "parabola": (5.91, 6.57, (0.032, 0.01), (0.065, 0.01), (0.102, 0.04), (0.099, 0.02)),
    "transposed_parabola": (17.86, 54.90, (0.141, 0.03), (0.107, 0.04), (0.398, 0.22), (0.147, 0.04)),
}


def test_setups(seed: int, duration: float, vehicle: str = "paper250") -> list:
    """The FlightSetups of ``python -m almpc.experiments.sim_test_flights --seed SEED``."""
    from almpc.flight import FlightSetup
    from almpc.trajectories import TEST_TRAJECTORIES

    return [FlightSetup(controller="geometric", scenario="default", reference=name, vehicle=vehicle,
                        duration=duration, seed=seed * 1000 + i) for i, name in enumerate(TEST_TRAJECTORIES)]


def peak_accelerations(record) -> tuple[float, float]:
    """Max norm of the true linear [m/s^2] and angular [rad/s^2] acceleration: finite differences of
    the true world velocity and body rate at the control rate."""
    from almpc.systems.state import V, W

    dt = record.control_dt
    v, w = record.x_true[:, V], record.x_true[:, W]
    if len(v) < 2:
        return float("nan"), float("nan")
    return (float(np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)) / dt),
            float(np.max(np.linalg.norm(np.diff(w, axis=0), axis=1)) / dt))


def evaluate_flights(flights: list[str], out: str, vehicle: str, seed: int) -> dict:
    """(on a worker) The flights (cache ``.npz`` files) as one Parquet dataset at ``out``, then
    ``almpc evaluate-prediction --json`` on it -> its JSON and the command."""
    from almpc.data.flightlog import FlightLog, write_dataset
    from almpc.flight import read_npz
    from almpc.flight.setup import CONTROL_DT

    logs = []
    for path in flights:
        r = read_npz(path)
        meta = {"name": r.reference, "reference": r.reference, "family": "test", "scenario": r.scenario,
                "plant_seed": r.meta.get("seed"), "controller": r.controller,
                "position_rmse": r.position_rmse_m, "completed": r.completed}
        logs.append(FlightLog(r.t, r.x_est, r.u_applied, "thrust", vehicle, meta))
    command = f"python -m almpc.experiments.sim_test_flights --out {out} --seed {seed}"
    write_dataset(out, logs, dt=CONTROL_DT, seed=seed, command=command)
    argv = ["evaluate-prediction", "--vehicle", vehicle, "--data", out, "--horizons", HORIZONS,
            "--json", "--quiet"]
    done = subprocess.run([sys.executable, "-m", "almpc", *argv], capture_output=True, text=True,
                          timeout=3600)
    if done.returncode != 0:
        tail = done.stderr.strip()[-300:]
        raise RuntimeError(f"almpc evaluate-prediction exited {done.returncode}: {tail}")
    return {"evaluation": json.loads(done.stdout), "command": "almpc " + " ".join(argv)}


def model_files(vehicle: str) -> tuple[str, ...]:
    from almpc.models import SHIPPED_DIR

    return tuple(str(p) for p in sorted(SHIPPED_DIR.glob(f"{vehicle}_*")) if p.is_file())


def run_table_iv(cfg, engine, log: list) -> list[dict]:
    """One seed: rows per trajectory (peak accelerations, v / w RMSE at :data:`HORIZON` per model)."""
    seed = cfg.seed + 1  # sim_test_flights' default: a seed the training flights did not use
    setups = test_setups(seed, cfg.duration or 20.0)
    records, paths = [], []
    from almpc.flight import read_npz
    from almpc.reproduce.engine import flight_task

    for setup in setups:
        path = engine.result_path(flight_task(setup))
        log.append({"label": setup.label, "controller": setup.controller, "scenario": setup.scenario,
                    "reference": setup.reference, "options": {}, "path": str(path)})
        records.append(read_npz(path))
        paths.append(str(path))
    dataset = Path(cfg.out) / f"sim_test_s{seed}.parquet"
    result = engine.call("almpc.reproduce.table_iv:evaluate_flights",
                         {"flights": paths, "out": str(dataset), "vehicle": "paper250", "seed": seed},
                         files=model_files("paper250"), label=f"evaluate-prediction s{seed}",
                         local=True)  # it reads the cache files: here, not on a remote worker
    groups = result["evaluation"].get("per_group", {})
    rows = []
    for setup, r in zip(setups, records, strict=True):
        dv, dw = peak_accelerations(r)
        row = {"reference": setup.reference, "status": r.status, "crashed": r.crashed,
               "crash_reason": r.crash_reason, "vdot_max": dv, "wdot_max": dw}
        for model, by_h in groups.get(setup.reference, {}).items():
            s = by_h.get(HORIZON, {})
            row[f"v_rmse_{model}"] = number_or_nan(s.get("v_rmse"))
            row[f"w_rmse_{model}"] = number_or_nan(s.get("w_rmse"))
        rows.append(row)
    return rows


