"""Leave-one-family-out generalisation study on a NanoBench directory, with the project's commands.

For every trajectory family F found in ``--data`` (never a fixed list: families are read from the
files' metadata / names):

1. a folder of links to the CSVs (and metadata) of every *other* family is made;
2. ``almpc train --kind discrete`` and ``--kind continuous`` train on it (same options; ``--kinds``
   picks which), and ``almpc identify`` identifies the physics parameters on it
   (``physics_identified``; ``--no-identify`` leaves that model out);
3. ``almpc evaluate-prediction --groups F --models ... --physics-identified ... --out F/evaluation``
   evaluates on F's flights only.

Results (one JSON per family and a Markdown table at the ``--table-horizon``) land in ``--out``.
Run it with ``nice``: each training is a separate ``almpc train`` process on one thread.

    almpc study lofo --data ../shared/data/nanobench --out runs/lofo -- --epochs 40
    # the heading-frame comparison of docs/beyond_paper.md (one folder per frame; the discrete model only)
    almpc study lofo --data ../shared/data/nanobench --out runs/lofo_heading --kinds discrete --no-identify \
        --discrete-args "--frame heading" -- --epochs 300 --patience 30 --seed 0 --dt 0.01 --loss cauchy \
        --loss-scale 1 --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from almpc.io import dumps_strict

MODELS = ("discrete", "continuous", "physics", "physics_identified", "constant_velocity")


def families_in(directory: Path) -> dict[str, list[Path]]:
    """``{family: [csv paths]}`` using the NanoBench loader's own family rule (metadata first)."""
    from almpc.data.nanobench import _read_metadata, family_of

    out: dict[str, list[Path]] = {}
    for csv in sorted(directory.glob("*.csv")):
        out.setdefault(family_of(csv.stem, _read_metadata(csv)), []).append(csv)
    return out


def link_folder(target: Path, csvs: list[Path]) -> Path:
    """A folder of symlinks to ``csvs`` and their ``*_metadata.yaml`` (and the README, if any)."""
    target.mkdir(parents=True, exist_ok=True)
    for csv in csvs:
        for src in (csv, csv.with_name(csv.stem + "_metadata.yaml")):
            link = target / src.name
            if src.is_file() and not link.exists():
                link.symlink_to(src.resolve())
    return target


def almpc(*args: str, log, ok_codes: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    """Run ``almpc ARGS`` in a subprocess; log the command, its wall time and, on failure, its stderr."""
    cmd = [sys.executable, "-m", "almpc", *args]
    log("$ almpc " + " ".join(args))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ | {"OPENBLAS_NUM_THREADS": "1"})
    log(f"  ({time.perf_counter() - t0:.1f} s, exit {proc.returncode})")
    if proc.returncode not in ok_codes:
        log(proc.stderr[-3000:])
        raise RuntimeError(f"almpc {' '.join(args)} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


KINDS = ("discrete", "continuous")


def run_family(data: Path, family: str, others: list[Path], out: Path, train_args: list[str],
               horizons: str, log, discrete_args: tuple[str, ...] = (),
               identify_args: tuple[str, ...] = (), kinds: tuple[str, ...] = KINDS, identify: bool = True,
               runner=None) -> dict:
    """Train ``kinds`` on ``others``, identify the physics (``identify``), evaluate on ``family``
    -> ``almpc evaluate-prediction``'s JSON (also kept as ``out/family/evaluation.json``).

    ``runner(*almpc_args, log=, ok_codes=)`` runs one ``almpc`` command (default :func:`almpc`: a
    subprocess); the evaluation is read from the ``--out`` folder it writes, not from stdout, so a
    runner need not capture it.
    """
    run = runner or almpc
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"--kinds: expected a non-empty subset of {KINDS}, got {tuple(kinds)}")
    fam_dir = out / family
    train_dir = link_folder(fam_dir / "train_data", others)
    files = {}
    for kind in kinds:
        path = fam_dir / f"{kind}.npz"
        if not path.is_file():  # an existing model is reused (reruns, or a shared baseline)
            extra = discrete_args if kind == "discrete" else ()
            run("train", "--data", str(train_dir), "--vehicle", "crazyflie", "--kind", kind,
                "--out", str(path), "--no-progress", *train_args, *extra, log=log)
        files[kind] = path
    physics = "none"
    if identify:
        identified = fam_dir / "physics_identified.json"
        if not identified.is_file():  # identified on the training families only, like the networks
            run("identify", "--data", str(train_dir), "--vehicle", "crazyflie", "--out", str(identified),
                *identify_args, log=log)
        physics = str(identified)
    models = ",".join(f"{k}={p}" for k, p in files.items())
    run("evaluate-prediction", "--vehicle", "crazyflie", "--data", str(data), "--groups", family,
        "--models", models, "--physics-identified", physics, "--horizons", horizons,
        "--out", str(fam_dir / "evaluation"), "--force", "--quiet", log=log,
        ok_codes=(0, 1))  # 1: nothing evaluable; the JSON says why
    result = json.loads((fam_dir / "evaluation" / "result.json").read_text())
    (fam_dir / "evaluation.json").write_text(dumps_strict(result, indent=1))
    return result


def markdown_table(results: dict[str, dict], horizon: str) -> str:
    """Rows = held-out family; columns = v and w pooled RMSE per model at ``horizon``."""
    head = ("| held-out family | flights | " + " | ".join(f"v {m}" for m in MODELS) + " | "
            + " | ".join(f"w {m}" for m in MODELS) + " |")
    lines = [head, "|" + "---|" * (2 + 2 * len(MODELS))]
    for family, r in results.items():
        cells = []
        for q in ("v_rmse", "w_rmse"):
            for m in MODELS:
                cells.append(_cell(r["models"].get(m, {}).get(horizon), q))
        lines.append(f"| {family} | {r['flights']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(summary: dict | None, q: str) -> str:
    """``0.123``; ``diverged in k of n windows; finite m: 0.123`` when windows diverged; ``-`` if none."""
    if not summary:
        return "-"
    value = "-" if summary[q] is None else f"{summary[q]:.3f}"
    if not summary.get("diverged"):
        return value
    text = f"diverged in {summary['diverged']} of {summary['windows_total']} windows"
    return text + (f"; finite {summary['windows']}: {value}" if summary["windows"] else "")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m almpc.evaluation.lofo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="NanoBench directory")
    p.add_argument("--out", type=Path, required=True, help="output folder (models, JSON, table)")
    p.add_argument("--horizons", default="0.01,0.1,0.5,1.0")
    p.add_argument("--table-horizons", default="0.1,0.5,1.0", help="horizons of the Markdown tables")
    p.add_argument("--families", default=None, help="only these held-out families (comma-separated)")
    p.add_argument("--discrete-args", default="",
                   help="extra `almpc train` options for the discrete model only, e.g. '--rollout-steps 5'")
    p.add_argument("--identify-args", default="",
                   help="extra `almpc identify` options, e.g. '--refine-horizon 0'")
    p.add_argument("--kinds", default=",".join(KINDS),
                   help="the learned models trained per fold (comma-separated subset of discrete,continuous)")
    p.add_argument("--no-identify", action="store_true",
                   help="no `almpc identify`: the physics_identified model is left out of the evaluation")
    p.add_argument("train_args", nargs=argparse.REMAINDER,
                   help="after --: options passed to both `almpc train` runs (e.g. -- --epochs 40)")
    args = p.parse_args(argv)
    train_args = [a for a in args.train_args if a != "--"]
    args.out.mkdir(parents=True, exist_ok=True)
    log_path = args.out / "log.txt"

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)
        with log_path.open("a") as fh:
            fh.write(msg + "\n")

    fams = families_in(args.data)
    chosen = [f.strip() for f in args.families.split(",")] if args.families else sorted(fams)
    results = {}
    for family in chosen:
        if family not in fams:
            raise ValueError(f"--families: {family!r} not in {sorted(fams)}")
        others = [c for f, cs in fams.items() if f != family for c in cs]
        results[family] = run_family(args.data, family, others, args.out, train_args, args.horizons, log,
                                     tuple(args.discrete_args.split()), tuple(args.identify_args.split()),
                                     kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()),
                                     identify=not args.no_identify)
    md = []
    for h in args.table_horizons.split(","):
        key = str(float(h))
        md += [f"### Horizon {key} s: pooled RMSE, v [m/s] and w [rad/s]", "",
               markdown_table(results, key), ""]
    (args.out / "table.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
