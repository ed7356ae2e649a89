"""Held-out simulated test flights: the paper's six test trajectories flown by the geometric controller.

``almpc collect`` never flies :data:`almpc.trajectories.TEST_TRAJECTORIES`; this module
does, with the same plant, controller and logging convention as :mod:`almpc.flight.collect` (the
state *estimate* the controller saw and the rotor thrusts *sent*, 100 Hz, input_kind "thrust"),
and writes one Parquet dataset that ``almpc evaluate-prediction --data FILE`` reads:

    python -m almpc.experiments.sim_test_flights --out runs/sim_test.parquet --seed 1

Each flight's ``meta["reference"]`` is the trajectory name, so the evaluation table has one row
per test trajectory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from almpc.data.flightlog import FlightLog, write_dataset

DEFAULT_DURATION_S = 20.0


def fly_test_trajectories(vehicle, names, *, scenario: str = "default", seed: int = 0,
                          duration: float = DEFAULT_DURATION_S) -> list[FlightLog]:
    """One flight per reference name; flight ``i`` uses plant seed ``seed * 1000 + i``."""
    from almpc.flight import FlightSetup, fly

    flights = []
    for i, name in enumerate(names):
        record = fly(FlightSetup(controller="geometric", scenario=scenario, reference=name,
                                 vehicle=vehicle.name, duration=duration, seed=seed * 1000 + i))
        meta = {"name": name, "reference": name, "family": "test", "scenario": scenario,
                "plant_seed": seed * 1000 + i, "controller": "geometric",
                "position_rmse": record.position_rmse_m, "completed": record.completed}
        if not record.completed:
            meta.update(status=record.status, crash_reason=record.crash_reason)
        flights.append(FlightLog(record.t, record.x_est, record.u_applied, "thrust", vehicle.name, meta))
        print(f"flew {name}: {len(record.t)} steps, {record.status}, position RMSE "
              f"{record.position_rmse_m:.3f} m", file=sys.stderr)
    return flights


def main(argv=None) -> int:
    from almpc.flight.setup import CONTROL_DT
    from almpc.io import check_output_file
    from almpc.systems.vehicles import get_vehicle
    from almpc.trajectories import TEST_TRAJECTORIES

    p = argparse.ArgumentParser(prog="python -m almpc.experiments.sim_test_flights", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output .parquet")
    p.add_argument("--vehicle", default="paper250")
    p.add_argument("--scenario", default="default")
    p.add_argument("--seed", type=int, default=1, help="plant seed (use one the training data did not)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="seconds per flight")
    p.add_argument("--trajectories", default=",".join(TEST_TRAJECTORIES))
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    args = p.parse_args(argv)
    if args.out.suffix != ".parquet":
        raise ValueError(f"--out: expected a .parquet file name, got {args.out}")
    check_output_file(args.out, force=args.force)  # before the flights, not after them
    names = [n.strip() for n in args.trajectories.split(",") if n.strip()]
    flights = fly_test_trajectories(get_vehicle(args.vehicle), names, scenario=args.scenario,
                                    seed=args.seed, duration=args.duration)
    command = " ".join(["python -m almpc.experiments.sim_test_flights", *(argv or sys.argv[1:])])
    write_dataset(args.out, flights, dt=CONTROL_DT, seed=args.seed, command=command,
                  extra_meta={"scenario": args.scenario, "signals": "x: state estimate seen by the "
                              "controller; u: rotor thrusts sent (after clipping)"})
    print(f"wrote {args.out}: {len(flights)} flights", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
