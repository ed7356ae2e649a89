"""``almpc study NAME [ARGS...]``: the studies that were ``python -m`` entry points, as one command.

    almpc study sim_test_flights --out runs/sim_test.parquet --seed 1     # Table IV's simulated flights
    almpc study lofo --data ../shared/data/nanobench --out runs/lofo      # leave-one-family-out
    almpc study losses_and_data_size losses --data DIR --out runs/losses
    almpc study output_form --epochs 40
    almpc study model_rule --data ../shared/data/nanobench --out runs/lofo_rule   # the Crazyflie model's rule
    almpc study lofo --help                                               # a study's own options

ARGS go to the study unchanged (each has its own --help). ``almpc reproduce`` runs the paper's
sections; these are the project's further studies (docs/reproduce.md).
"""

from __future__ import annotations

import argparse
import importlib

STUDIES = {
    "sim_test_flights": "almpc.experiments.sim_test_flights",
    "lofo": "almpc.evaluation.lofo",
    "losses_and_data_size": "almpc.experiments.studies.losses_and_data_size",
    "output_form": "almpc.experiments.studies.output_form",
    "model_rule": "almpc.evaluation.lofo_rule",
}


def register(sub) -> None:
    p = sub.add_parser("study", help="the project's studies (formerly python -m ...)", description=__doc__)
    p.add_argument("name", choices=tuple(STUDIES))
    p.add_argument("args", nargs=argparse.REMAINDER, help="the study's own arguments")
    p.set_defaults(func=main)


def main(args) -> int:
    module = importlib.import_module(STUDIES[args.name])
    try:
        return int(module.main(list(args.args)) or 0)
    except SystemExit as exit_:  # a study's argparse: --help (0) or bad input (2)
        return exit_.code if isinstance(exit_.code, int) else 2
