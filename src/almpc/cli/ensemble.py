"""``almpc ensemble``: merge discrete-time models into one network that predicts their mean.

The members (same vehicle, step, frame, input map and depth; different seeds or data) become one
model file whose network output is the mean of theirs, built exactly (block-diagonal hidden layers,
:mod:`almpc.models.ensemble`): ``almpc fly``, the MPC and the online learner take it as any model.

    almpc ensemble runs/cf_s0.npz runs/cf_s1.npz --out runs/cf_ensemble.npz

The file's provenance lists each member's path, weights hash, seed and command.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("ensemble", help="merge discrete models into one network (the mean of theirs)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("members", nargs="+", type=Path, metavar="MODEL", help="discrete model files (>= 2)")
    p.add_argument("--out", required=True, type=Path, help="model file to write (.npz)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.set_defaults(func=run)


def run(args) -> int:
    from almpc.io import check_output_file
    from almpc.learning.provenance import provenance
    from almpc.models.ensemble import merge_discrete
    from almpc.models.files import load_model, read_header, save_model

    check_output_file(args.out, force=args.force)
    if len(args.members) < 2:
        raise ValueError(f"MODEL: expected at least 2 model files, got {len(args.members)}")
    models, records = [], []
    for path in args.members:
        models.append(load_model(path, kind="discrete"))
        header = read_header(path)
        prov = header.get("provenance", {})
        records.append({"path": str(path), "arrays_sha256": header.get("arrays_sha256"),
                        "seed": prov.get("seed"), "command": prov.get("command"), "data": prov.get("data")})
    merged = merge_discrete(models)
    data = [r["data"] for r in records]
    record = provenance(command=getattr(args, "command_line", None),
                        extra={"ensemble": {"members": records},
                               "data": data[0] if all(d == data[0] for d in data) else None})
    save_model(merged, args.out, provenance=record)
    print(f"wrote {args.out}: {len(models)} members, hidden sizes {list(merged.hidden_sizes)}",
          file=sys.stderr)
    return 0
