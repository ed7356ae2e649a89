"""The flight arguments shared by ``almpc sim``, ``fly`` and ``demo``, and how they are flown.

Every one of those commands builds one :class:`almpc.flight.FlightSetup` from these arguments and
flies it with :func:`almpc.flight.fly` (the defaults are the setup's own), so ``sim`` and ``fly``
differ only in what they write and print.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_flight_arguments(p, *, reference_default: str | None = "circle") -> None:
    from almpc.control.controllers import CONTROLLER_NAMES, LEARNERS
    from almpc.flight.setup import PLANTS

    p.add_argument("--controller", default="adaptive", choices=CONTROLLER_NAMES)
    p.add_argument("--scenario", default="default",
                   help="simulator scenario, composable with +, e.g. payload, mixed_props, payload+wind_gust")
    p.add_argument("--reference", default=reference_default, required=reference_default is None,
                   help="reference name, e.g. hover, circle, lemniscate (almpc.trajectories.REFERENCE_NAMES)")
    p.add_argument("--vehicle", default="paper250", help="paper250 or crazyflie")
    p.add_argument("--duration", type=float, default=20.0, help="flight time [s] (0, 86400]")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario's random streams (>= 0)")
    p.add_argument("--plant", default="sim", choices=PLANTS,
                   help="sim: almpc's simulator; rotorpy: RotorPy's multirotor (pip install rotorpy)")
    p.add_argument("--plant-params", default=None, metavar="FACTORS",
                   help="the vehicle the plant simulates, as factors of the nominal one, e.g. "
                        "'mass=1.25,inertia=0.8,body_drag=2' (fields of almpc.systems.perturbation."
                        "PlantParameters; translational_lift=K, flapping=K on rotorpy); controllers keep "
                        "the nominal vehicle")
    p.add_argument("--model", default=None, help="model file (default: the shipped model of the vehicle)")
    p.add_argument("--learner", default="kalman", choices=LEARNERS,
                   help="online learner: kalman (default: Kalman last layer, beyond the paper), sgd (the "
                        "paper's, with --lr and --batch-size), rls (docs/active_learning.md)")
    p.add_argument("--lr", type=float, default=None,
                   help="SGD learning rate (default 2e-4); only with --learner sgd: another learner "
                        "refuses it (it has no learning rate)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="SGD batch size B (default 20); only with --learner sgd, like --lr")
    p.add_argument("--altitude", type=float, default=None, help="hover altitude [m] (hover reference)")
    p.add_argument("--options", default=None,
                   help='JSON object of ActiveLearningOptions fields, e.g. \'{"prior_weight": 1.0}\'')
    p.add_argument("--no-guard", action="store_true",
                   help="the paper's raw loop: no estimate guard, and the learner without guard rails")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--json", action="store_true", help="print the summary as one strict JSON line")


def parse_options(text: str | None, arg: str = "--options") -> dict:
    """``--options`` JSON -> dict (errors name the flag)."""
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{arg}: expected a JSON object, e.g. '{{\"prior_weight\": 1.0}}'; {err}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{arg}: expected a JSON object of ActiveLearningOptions fields, got {text!r}")
    return value


# FlightSetup field -> the flag that sets it (for error messages that name the argument).
_FLAGS = {"controller": "--controller", "scenario": "--scenario", "reference": "--reference",
          "vehicle": "--vehicle", "duration": "--duration", "seed": "--seed", "plant": "--plant",
          "model_path": "--model", "learner": "--learner", "lr": "--lr", "batch_size": "--batch-size",
          "altitude": "--altitude", "options": "--options", "model": "--model",
          "plant_parameters": "--plant-params"}


def setup_from_args(args):
    """The :class:`FlightSetup` of the parsed flight arguments; a ValueError names the flag."""
    from almpc.flight import FlightSetup
    from almpc.flight.setup import validate_options
    from almpc.systems.perturbation import PlantParameters

    options = validate_options(parse_options(args.options), arg="--options")
    physical = getattr(args, "plant_params", None)
    physical = PlantParameters.parse(physical).changed() if physical else {}
    if args.no_guard:
        options = {"guard_rails": False, **options}
    sgd = check_sgd_arguments(args, options)
    try:
        return FlightSetup(controller=args.controller, scenario=args.scenario, reference=args.reference,
                           vehicle=args.vehicle, duration=args.duration, seed=args.seed, plant=args.plant,
                           model_path=args.model, learner=args.learner, altitude=args.altitude,
                           options=options, guard_estimates=not args.no_guard, plant_parameters=physical,
                           **sgd)
    except ValueError as err:
        raise ValueError(flag_message(str(err))) from None


SGD_ONLY = {"lr": "--lr", "batch_size": "--batch-size"}  # ActiveLearningOptions field -> flag


def check_sgd_arguments(args, options: dict) -> dict:
    """The SGD learner's ``lr`` / ``batch_size`` given on the command line (``--lr``, ``--batch-size``;
    FlightSetup keywords), after checking that the flight's learner (``--options``' ``learner``, else
    ``--learner``) is ``sgd`` when any of them is given, there or in ``--options``: the other learners
    have no learning rate or batch, and silently ignoring one would fly another experiment than asked."""
    learner = options.get("learner", args.learner)
    given = {field: getattr(args, field) for field in SGD_ONLY if getattr(args, field) is not None}
    if learner != "sgd":
        for field, flag in SGD_ONLY.items():
            where = flag if field in given else f"--options {field}" if field in options else None
            if where:
                raise ValueError(f"{where}: applies to the sgd learner only; the {learner} learner does not "
                                 f"use it (fly --learner sgd, or set the {learner} learner's own fields "
                                 f"in --options, docs/active_learning.md)")
    return given


def flag_message(message: str) -> str:
    """``"duration: expected ..."`` -> ``"--duration: expected ..."`` for the fields with a flag."""
    field, sep, rest = message.partition(":")
    return f"{_FLAGS[field]}:{rest}" if sep and field in _FLAGS else message


def fly_and_report(args, setup, out: Path | None, stem: str) -> int:
    """Fly ``setup``; write ``out/stem.{npz,parquet,png}`` (checked before flying); print the
    summary; return the exit code (0 completed, 3 crashed, 130 interrupted, 1 failed)."""
    from almpc.cli import EXIT_CRASHED, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
    from almpc.flight import FlightFailed, FlightInterrupted, dumps_strict, fly
    from almpc.flight.setup import OUTPUT_FORMATS
    from almpc.io import check_output_dir

    if out is not None:
        check_output_dir(out, force=args.force, outputs=tuple(f"{stem}.{f}" for f in OUTPUT_FORMATS))
    target = None if out is None else Path(out) / stem
    try:
        record = fly(setup, out=target, command_line=args.command_line, progress=_progress(args, setup))
    except (FlightInterrupted, FlightFailed) as err:
        record = err.record
    summary = record.summary()
    if args.json:
        print(dumps_strict(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>30}: {value}")
        if target is not None:
            print(f"{'written':>30}: {', '.join(str(target) + '.' + f for f in OUTPUT_FORMATS)}")
    _warn_failures(record)
    sys.stdout.flush()
    return {"completed": EXIT_OK, "crashed": EXIT_CRASHED, "interrupted": EXIT_INTERRUPTED,
            "failed": EXIT_FAILED}[record.status]


def _warn_failures(record) -> None:
    from almpc.flight.record import failure_counts

    failures = failure_counts(record.counters)
    if failures:
        text = ", ".join(f"{k} {v}" for k, v in sorted(failures.items()))
        print(f"almpc: warning: {record.status} flight with failures: {text}", file=sys.stderr)
    if record.status == "failed":
        print(f"almpc: error: the flight stopped on {record.error}", file=sys.stderr)


def _progress(args, setup):
    """A progress bar on stderr for flights longer than 30 s of simulated time (not with --json)."""
    if args.json or setup.duration <= 30.0 or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=int(round(setup.duration / setup.control_dt)), unit="step", desc=setup.label)

    def update(k: int, n: int) -> None:
        bar.update(1)
        if k == n:
            bar.close()

    return update
