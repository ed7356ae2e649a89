"""The paper's Table VI on the real problem: the shipped 64-32-32 network and the paper's four Table VI
architectures, trained on simulator data, fed a recorded replay in almpc and acados (same run).

Not part of the package: a command around :func:`almpc.benchmarks.table_vi.run_table_vi` (the module
doc says what is timed). Run it with the project's Python::

    .venv/bin/python benchmarks/table_vi.py --acados-python ../acados_venv/bin/python --json OUT.json

1. training (cached under ``$ALMPC_CACHE_DIR/table_vi``): ``--recipe full`` (default) is the whole
   default collection (24 flights of 25 s, 10 min of flight) and 40 epochs with patience 10 per
   architecture; ``--recipe quick`` the package default (4 flights of 6 s, 30 epochs). It runs in a
   child process under ``nice -n 10``, so that only the timing step runs at normal priority;
2. the timing: ``run_table_vi`` on ``--flight`` (default the transposed parabola), ``--calls``
   timed solves and control steps per network after ``--lead`` s and ``--warmup`` solves, pinned to
   one core; with ``--acados-python`` through ``benchmarks/acados_side_by_side.py`` (almpc and
   acados alternating chunk by chunk), else acados "skipped".

``--models DIR`` takes ``DIR/<architecture>.npz`` where present instead of training. The table goes to
stdout, the whole result (rows, load average, recipe) to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from almpc.benchmarks import table_vi as tv

RECIPES = {"full": tv.FULL_RECIPE, "quick": tv.QUICK_RECIPE}


def _architectures(text: str) -> list[list[int]]:
    try:
        return [[int(w) for w in a.split("-")] for a in text.split(",") if a.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected e.g. 64-64-32,128-64-32, got {text!r}") from err


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--architectures", type=_architectures,
                   default=[list(a) for a in tv.PAPER_ARCHITECTURES],
                   help="comma list of hidden sizes, e.g. 64-64-32,128-64-32 (default: the paper's four)")
    p.add_argument("--recipe", choices=tuple(RECIPES), default="full", help="training recipe (module doc)")
    p.add_argument("--seed", type=int, default=0, help="collection, split and training seed")
    p.add_argument("--flight", default=tv.DEFAULT_FLIGHT, help="recorded flight vehicle/scenario/reference")
    p.add_argument("--lead", type=float, default=0.3, help="seconds of the flight skipped before --warmup")
    p.add_argument("--calls", type=int, default=500, help="timed solves / control steps per network")
    p.add_argument("--warmup", type=int, default=100, help="untimed solves after --lead")
    p.add_argument("--qp-backend", default="auto")
    p.add_argument("--acados-python", default=None, help="Python of the acados environment")
    p.add_argument("--acados-network", choices=("sx", "mx"), default="sx",
                   help="acados_side_by_side.py --acados-network (the network's CasADi form)")
    p.add_argument("--core", type=int, default=None)
    p.add_argument("--no-shipped", dest="shipped", action="store_false",
                   help="leave out the shipped 64-32-32")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="use DIR/<architecture>.npz where present instead of training (e.g. networks "
                        "whose acados solvers are built already)")
    p.add_argument("--json", default=None, help="write the whole result to this file")
    p.add_argument("--train-only", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    recipe = RECIPES[args.recipe]
    if args.train_only:
        tv.trained_models(args.architectures, recipe, args.seed, log=log)
        return 0
    given = {tv.arch_name(a): Path(args.models) / f"{tv.arch_name(a)}.npz" for a in args.architectures
             if args.models}
    given = {name: path for name, path in given.items() if path.is_file()}
    missing = [a for a in args.architectures if tv.arch_name(a) not in given
               and not tv.model_path(a, recipe, args.seed).exists()]
    if missing:
        subprocess.run(["nice", "-n", "10", sys.executable, __file__, "--train-only", "--recipe", args.recipe,
                        "--seed", str(args.seed), "--architectures",
                        ",".join(tv.arch_name(a) for a in missing)], check=True)
    out = tv.run_table_vi(args.architectures, args.calls, args.warmup, args.seed, recipe=recipe, models=given,
                          include_shipped=args.shipped, flight=args.flight, lead_s=args.lead,
                          qp_backend=args.qp_backend, acados_python=args.acados_python, core=args.core,
                          acados_args=["--acados-network", args.acados_network], acados_timeout_s=840,
                          log=log)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    print(table(out))
    return 0


def table(out: dict) -> str:
    """Markdown: per network almpc's RTI and split, acados's call, and the control-step split [ms]."""
    head = ["architecture", "active", "IPM it.", "almpc RTI median / p99", "linearise", "QP assembly", "QP",
            "acados call median / p99 (C only)", "almpc / acados", "Nominal step",
            "Adaptive step median / p99", "update", "UT + weights", "MPC", "Adaptive / Nominal"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in out["rows"]:
        acados = (f"{r['acados_rti_ms_median']:.3f} / {r['acados_rti_ms_p99']:.2f} "
                  f"({r['acados_acados_solve_ms_median']:.3f})" if "acados_rti_ms_median" in r else "skipped")
        ratio = f"{r['ratio_almpc_over_acados']:.3f}" if "ratio_almpc_over_acados" in r else ""
        cells = [r["architecture"] + (" (shipped)" if r["model"] == "shipped" else ""),
                 f"{100 * r['active_bounds_share']:.0f}%", f"{r['qp_ipm_iterations_mean']:.2f}",
                 f"{r['rti_ms_median']:.3f} / {r['rti_ms_p99']:.2f}", f"{r['linearize_ms_median']:.3f}",
                 f"{r['assembly_ms_median']:.3f}", f"{r['qp_ms_median']:.3f}", acados, ratio,
                 f"{r['nominal_step_ms_median']:.3f}",
                 f"{r['adaptive_step_ms_median']:.3f} / {r['adaptive_step_ms_p99']:.2f}",
                 f"{r['update_ms_median']:.3f}", f"{r['unscented_ms_median']:.3f}",
                 f"{r['mpc_ms_median']:.3f}",
                 f"{r['adaptive_over_nominal']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    load = out["loadavg_at_start"][0], out["loadavg_at_end"][0]
    return "\n".join(lines) + (f"\n{out['flight']}, {out['calls']} timed solves after {out['lead_s']:g} s + "
                               f"{out['warmup']}; core {out['core']}, load average {load[0]:.2f} -> "
                               f"{load[1]:.2f}; acados: {out['acados']}")


if __name__ == "__main__":
    sys.exit(main())
