"""``almpc reproduce --out DIR``: the paper's experiments in parallel, cached, into one report.

    almpc reproduce --out results/paper --quick                  # every section, 1 seed, short flights
    almpc reproduce --out results/paper --only payload,loops     # two sections, full settings
    almpc reproduce --out results/paper --workers 1              # serial, in this process (bit-identical)
    ray start --head --port 6380 && almpc reproduce --out DIR --address 127.0.0.1:6380   # join a cluster

Writes DIR/index.html (self-contained, open it in a browser) and DIR/report.md. Every flight is a
task cached under DIR/cache by a hash of its full setup and the model file's bytes: rerun the same
command after an interruption and it resumes; rerun a finished one and only the report is redrawn.
A code change gives new tasks (the code digest is in every hash); `--redraw` draws the report from the
cached tasks anyway (after a fix of the report's own code), naming the code that computed them.
Sections: payload, mixed_props, wind, trajectories, ua_ablation, loops, mass_growth, hyperparams,
wind_line, table_iv, table_iv_real, table_vi, faults, soak, study, study_heading, study_output_form
(docs/reproduce.md).
`almpc reproduce --out DIR --summary-md README_part.md` writes the summary table of a finished run.
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="the paper's experiments in parallel into one report",
                       description=__doc__)
    p.add_argument("--out", required=True, help="output directory (report, cache)")
    p.add_argument("--only", default=None, help="comma-separated section names (default: all)")
    p.add_argument("--quick", action="store_true", help="1 seed, shorter flights, fewer loops")
    p.add_argument("--workers", type=int, default=None,
                   help="CPUs for the local Ray (default: every core); 1: serial in this process")
    p.add_argument("--address", default=None, help="join a running Ray cluster (host:port)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per section (default: the mode's)")
    p.add_argument("--model", default=None, help="learned model file (default: the shipped one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--redraw", action="store_true",
                   help="compute nothing: redraw the report from the tasks cached in --out, found by their "
                        "configuration whatever code computed them (after a fix of the report's code; a "
                        "task not in the cache fails; the report names the code digests the tasks came "
                        "from). Give the mode and options of the run that computed them")
    p.add_argument("--summary-md", nargs="?", const="-", default=None, metavar="FILE",
                   help="run nothing: write the summary table of the finished run in --out as markdown "
                        "(for the README) to FILE, or stdout")
    p.set_defaults(func=main)


def main(args) -> int:
    from almpc.cli import EXIT_FAILED, EXIT_INTERRUPTED
    from almpc.reproduce import reproduce

    if args.summary_md is not None:
        from pathlib import Path

        from almpc.reproduce.report import summary_markdown

        text = summary_markdown(args.out)
        if args.summary_md == "-":
            print(text, end="")
        else:
            Path(args.summary_md).write_text(text)
            print(f"wrote {args.summary_md}")
        return 0
    only = None if args.only is None else tuple(n.strip() for n in args.only.split(",") if n.strip())
    if args.seeds is not None and args.seeds < 1:
        raise ValueError(f"--seeds: expected an integer >= 1, got {args.seeds}")
    try:
        done = reproduce(args.out, only=only, quick=args.quick, workers=args.workers, address=args.address,
                         seeds=args.seeds, model_path=args.model, progress=not args.no_progress,
                         redraw=args.redraw)
    except KeyboardInterrupt:
        print(f"almpc reproduce: interrupted; finished tasks are cached under {args.out}/cache; rerun the "
              "same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    c = done["counts"]
    print(f"wrote {done['index']} and {done['report']}; tasks: {c['cached']} cached, {c['new']} new, "
          f"{c['failed']} failed")
    for f in done["failures"]:
        print(f"failed: {f['task']}: {f['error']}", file=sys.stderr)
    stopped = [f"{name} {text}" for name, r in done["results"].items() for text in r.failures]
    for text in stopped:  # a seed of a section that stopped (on a failed task or before any)
        print(f"section not complete: {text}", file=sys.stderr)
    return EXIT_FAILED if done["failures"] or stopped else 0
