"""``almpc experiment NAME``: one of the paper's closed-loop experiments -> results table.

    almpc experiment payload --out results/          # writes results/payload.md and .json
    almpc experiment ua_ablation --loops 2 --model my_model.npz --seeds 5   # + Table V summary
    almpc experiment hyperparams --seeds 1 --loops 1,25,50 --workers 2      # Tables VII-IX grids
    almpc experiment faults --faults nan_burst,rotor_loss --references hover --seeds 2
    almpc experiment soak --minutes 30 --seeds 1
    almpc experiment convergence --scenarios mass_offset,wind_step --learner rls --workers 2

Names: payload, mixed_props, wind, ua_ablation, loops, mass_growth, hyperparams, trajectories,
faults, soak, convergence, epistemic (see ``almpc.experiments.paper``). Flights are simulated at 100 Hz;
expect seconds of wall time per simulated second on one core. Every flight is kept as
``DIR/flights/.../<label>.npz`` the moment it ends; after an interruption (exit 130) ``--resume``
reads those back instead of flying them again. Numbers are means over the completed flights;
crashes and every failure counter are columns of their own.
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    from almpc.control.controllers import PAPER_CONTROLLERS
    from almpc.experiments.paper import EXPERIMENT_NAMES

    p = sub.add_parser("experiment", help="run one of the paper's experiments", description=__doc__)
    p.add_argument("name", choices=EXPERIMENT_NAMES)
    p.add_argument("--out", default="results", help="output directory")
    p.add_argument("--duration", type=float, default=None, help="flight time [s] (default: the experiment's)")
    p.add_argument("--loops", default=None,
                   help="loops (ua_ablation, loops: one integer; hyperparams: the tables' loops, "
                        "default 1,25,50)")
    p.add_argument("--batch-sizes", default=None, help="hyperparams: comma-separated (default 1,10,20,40)")
    p.add_argument("--lrs", default=None, help="hyperparams: comma-separated (default 2e-1,2e-3,2e-5,2e-7)")
    p.add_argument("--faults", default=None,
                   help="faults: comma-separated fault names (almpc.flight.faults; default all; lr_shock "
                        "only with the sgd learner), soak: the names drawn from (default all but rotor_loss)")
    p.add_argument("--references", default=None, help="faults: hover and/or circle (default both)")
    p.add_argument("--minutes", type=float, default=None, help="soak: simulated minutes (default 3)")
    p.add_argument("--scenarios", default=None,
                   help="convergence: comma-separated (default all of "
                        "almpc.experiments.convergence.CONVERGENCE_SCENARIOS); epistemic: the cases "
                        "(test trajectories, payload, mixed_props, wind; default all)")
    p.add_argument("--workers", type=int, default=None,
                   help="hyperparams, faults, convergence: flights in parallel processes (default 1)")
    p.add_argument("--no-guard", action="store_true",
                   help="the paper's raw loop: no estimate guard and guard_rails=False")
    p.add_argument("--seed", type=int, default=0, help="first scenario seed")
    p.add_argument("--seeds", type=int, default=3, help="seeds per flight (seed, seed+1, ...): mean ± std")
    p.add_argument("--options", default=None,
                   help='JSON of ActiveLearningOptions fields for every learned controller, '
                        'e.g. \'{"prior_weight": 1e-2}\'')
    p.add_argument("--model", default=None, help="learned model file (default: the shipped one)")
    p.add_argument("--learner", default=None, choices=("sgd", "rls", "kalman"),
                   help="online learner of the learned controllers (default: sgd, the paper's, which these "
                        "experiments reproduce; epistemic: rls; almpc fly's default is kalman)")
    p.add_argument("--controllers", default=None,
                   help="comma-separated subset of: " + ",".join(PAPER_CONTROLLERS))
    p.add_argument("--save-logs", action="store_true", help="also write every flight's .npz log")
    p.add_argument("--json", action="store_true", help="print the rows as one strict JSON line")
    p.add_argument("--resume", action="store_true",
                   help="reuse the flights kept under DIR/flights/ from an earlier (interrupted) run")
    p.add_argument("--force", action="store_true", help="overwrite an earlier run's table in DIR")
    p.set_defaults(func=main)


def main(args) -> int:
    from threadpoolctl import threadpool_limits

    from almpc.cli import EXIT_INTERRUPTED
    from almpc.cli.flight_args import parse_options
    from almpc.experiments.paper import SUMMARIES, ExperimentConfig, markdown_mean_std, run_experiment
    from almpc.flight import dumps_strict
    from almpc.flight.setup import validate_options
    from almpc.io import check_output_dir

    controllers = None if args.controllers is None else tuple(c.strip() for c in args.controllers.split(","))
    options = validate_options(parse_options(args.options), arg="--options")
    loops, params = experiment_params(args)
    cfg = ExperimentConfig(out=args.out, duration=args.duration, seed=args.seed, model_path=args.model,
                           controllers=controllers, loops=loops, save_logs=args.save_logs,
                           seeds=args.seeds, options=options, resume=args.resume, guard=not args.no_guard,
                           params=params, learner=args.learner)
    check_output_dir(args.out, force=args.force or args.resume,
                     outputs=(f"{args.name}.md", f"{args.name}.json"))
    # Not for safety (docs/mpc.md "Threads": the segfault did not reproduce): the controller's
    # small matrix products are slower, not faster, with BLAS threads on shared cores.
    try:
        with threadpool_limits(1):
            rows, md = run_experiment(args.name, cfg)
    except KeyboardInterrupt:  # FlightInterrupted, or Ctrl-C while --workers processes fly
        print(f"almpc experiment: interrupted; the finished flights are kept under {args.out}/flights/; "
              f"rerun with --resume to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.json:
        print(dumps_strict({"experiment": args.name, "table": str(md), "rows": rows}))
    else:
        print(markdown_mean_std(rows))
        if args.name in SUMMARIES:  # e.g. ua_ablation's Table V with the fixed-weights control
            print(SUMMARIES[args.name](rows))
        print(f"written: {md} and {md.with_suffix('.json')}")
    return 0


def _list(text: str | None, kind, arg: str):
    if text is None:
        return None
    try:
        return tuple(kind(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{arg}: expected comma-separated {kind.__name__} values, got {text!r}") from None


def fault_list(text: str) -> tuple:
    """``"nan_burst,rotor_loss:t=4,factor=0.6"`` -> ``("nan_burst", "rotor_loss:t=4,factor=0.6")``: a
    ``key=value`` piece belongs to the fault before it."""
    out: list[str] = []
    for piece in (p.strip() for p in text.split(",")):
        if "=" in piece and ":" not in piece and out:
            out[-1] += "," + piece
        elif piece:
            out.append(piece)
    return tuple(out)


# flag -> the experiments that take it
_ONLY = {"batch_sizes": ("hyperparams",), "lrs": ("hyperparams",), "faults": ("faults", "soak"),
         "references": ("faults",), "minutes": ("soak",), "scenarios": ("convergence", "epistemic"),
         "workers": ("hyperparams", "faults", "convergence")}


def experiment_params(args) -> tuple:
    """``(cfg.loops, cfg.params)`` from the flags; a flag the experiment does not take is refused."""
    for flag, names in _ONLY.items():
        if getattr(args, flag) is not None and args.name not in names:
            raise ValueError(f"--{flag.replace('_', '-')}: only for {', '.join(names)}, not {args.name}")
    loops = _list(args.loops, int, "--loops")
    params = {}
    if args.name == "hyperparams":
        if loops is not None:
            params["loops"] = loops
        loops = None
    elif loops is not None and len(loops) != 1:
        raise ValueError(f"--loops: {args.name} takes one integer, got {args.loops!r}")
    else:
        loops = loops[0] if loops else None
    if args.faults is not None:
        params["faults"] = fault_list(args.faults)
    for flag, key, kind in (("batch_sizes", "batch_sizes", int), ("lrs", "learning_rates", float),
                            ("references", "references", str), ("scenarios", "scenarios", str)):
        value = _list(getattr(args, flag), kind, f"--{flag.replace('_', '-')}")
        if value is not None:
            params["cases" if args.name == "epistemic" and key == "scenarios" else key] = value
    if args.minutes is not None:
        params["minutes"] = args.minutes
    if args.workers is not None:
        params["workers"] = args.workers
    return loops, params
