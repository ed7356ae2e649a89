"""Learned Crazyflie flights with and without the rigid body's input path (docs/models.md, "The input
path of a model trained on real logs"): every cell flown with ``input_prior`` "none" and "auto", one
JSON line per flight on stdout (status, crash time, position RMSE, the counters that are not 0).

    PYTHONPATH=src nice -n 10 python benchmarks/crazyflie_input_prior.py --seeds 0,1 --duration 10
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

from almpc.flight import FlightSetup, fly

CELLS = (
    *((c, s, "hover") for s in ("default", "heavy", "wind") for c in ("static", "static_ol", "adaptive")),
    *((c, "default", "circle") for c in ("static", "static_ol", "adaptive")),
    *(("adaptive", s, "hover") for s in ("payload", "mixed_props", "wind_gust")),
    ("adaptive", "wind", "circle"),
)
QUIET = ("mpc_success", "learner_extrapolated_updates")  # a count of successes and an event, not failures


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1", help="comma list of flight seeds")
    ap.add_argument("--duration", type=float, default=10.0, help="flight duration [s]")
    ap.add_argument("--learner", default="kalman", help="online learner of Static+OL and Adaptive")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    crashed = {"none": 0, "auto": 0}
    for (ctrl, scen, ref), seed, prior in itertools.product(CELLS, seeds, ("none", "auto")):
        t0 = time.perf_counter()
        r = fly(FlightSetup(ctrl, scen, ref, vehicle="crazyflie", duration=args.duration, seed=seed,
                            learner=args.learner, options={"input_prior": prior}))
        crashed[prior] += r.status == "crashed"
        print(json.dumps({"controller": ctrl, "scenario": scen, "reference": ref, "seed": seed,
                          "input_prior": prior, "status": r.status, "crash_time_s": r.crash_time_s,
                          "position_rmse_m": r.position_rmse_m,
                          "counters": {k: v for k, v in r.counters.items() if v and k not in QUIET},
                          "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)
    print(json.dumps({"crashed": crashed, "flights_per_setting": len(CELLS) * len(seeds)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
