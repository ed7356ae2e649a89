"""Learned Crazyflie flights with and without the rigid body's input path (docs/models.md, "The input
path of a model trained on real logs"): every cell flown with ``input_prior`` "none" and "auto", one
JSON line per flight on stdout (status, crash time, position RMSE, the failure counters that are not 0).

    PYTHONPATH=src nice -n 10 python benchmarks/crazyflie_input_prior.py --seeds 0,1 --duration 10

``--compare KEY=A,B`` flies the cells with another ``ActiveLearningOptions`` field set to each value
(``true``/``false`` for a flag), ``--cells online`` only those with online learning, e.g. the
learner's view of the prior (docs/models.md, "What the online learner learns with the prior"):

    PYTHONPATH=src python benchmarks/crazyflie_input_prior.py --compare learn_planned_model=false,true \
        --cells online
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

from almpc.flight import FlightSetup, fly
from almpc.flight.record import failure_counts

CELLS = (
    *((c, s, "hover") for s in ("default", "heavy", "wind") for c in ("static", "static_ol", "adaptive")),
    *((c, "default", "circle") for c in ("static", "static_ol", "adaptive")),
    *(("adaptive", s, "hover") for s in ("payload", "mixed_props", "wind_gust")),
    ("adaptive", "wind", "circle"),
)


def _value(text: str):
    return {"true": True, "false": False}.get(text.lower(), text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1", help="comma list of flight seeds")
    ap.add_argument("--duration", type=float, default=10.0, help="flight duration [s]")
    ap.add_argument("--learner", default="kalman", help="online learner of Static+OL and Adaptive")
    ap.add_argument("--compare", default="input_prior=none,auto",
                    help="KEY=A,B: an ActiveLearningOptions field and the values flown (%(default)s)")
    ap.add_argument("--cells", choices=("all", "online"), default="all",
                    help="every cell, or those with online learning (Static+OL, Adaptive)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    key, _, values = args.compare.partition("=")
    values = [_value(v) for v in values.split(",")]
    cells = [c for c in CELLS if args.cells == "all" or c[0] != "static"]
    crashed = {str(v): 0 for v in values}
    for (ctrl, scen, ref), seed, value in itertools.product(cells, seeds, values):
        t0 = time.perf_counter()
        r = fly(FlightSetup(ctrl, scen, ref, vehicle="crazyflie", duration=args.duration, seed=seed,
                            learner=args.learner, options={key: value}))
        crashed[str(value)] += r.status == "crashed"
        print(json.dumps({"controller": ctrl, "scenario": scen, "reference": ref, "seed": seed,
                          key: value, "status": r.status, "crash_time_s": r.crash_time_s,
                          "position_rmse_m": r.position_rmse_m, "counters": failure_counts(r.counters),
                          "wall_s": round(time.perf_counter() - t0, 1)}), flush=True)
    print(json.dumps({"crashed": crashed, "flights_per_setting": len(cells) * len(seeds)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
