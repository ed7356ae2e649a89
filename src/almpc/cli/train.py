"""``almpc train``: fit the discrete-time model (or the continuous-time baseline) to flights.

Data: anything :func:`almpc.data.sources.load_flights` reads (the project's Parquet datasets,
NanoBench CSV directories, bags); its input kind must be one the vehicle takes (PWM only for a
vehicle with a PWM map). The data-cleaning report (files and rows dropped, with reasons) is
printed and stored in the model's provenance. The split is by whole flights. The model file
(``--out``, checked before any work: an existing file needs --force) holds weights,
normalisation, architecture, step, vehicle, input kind and provenance. A checkpoint
``<out>.ckpt`` (training config, data hash, vehicle) is written every ``--checkpoint-every``
epochs; ``--resume`` continues it and refuses one of other data, vehicle or settings, naming
what differs; a finished run removes it. A NaN/inf loss stops the run (exit 1, no model).
"""

from __future__ import annotations

import argparse
import json
import sys

# = almpc.models.mlp.POSITION_UPDATES (tested); spelled out so that the CLI's parser stays free of
# the model package's casadi import.
POSITION_UPDATES = ("euler", "trapezoid")
FRAMES = ("world", "heading")  # = almpc.models.heading.FRAMES (tested)
KINDS = ("discrete", "continuous", "residual_physics", "lstm", "history_mlp")  # = offline.KINDS (tested)
LSTM_DEFAULT_HORIZON = 50


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 64,32,32, "
                                         f"got {text!r}") from err
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive widths, got {text!r}")
    return sizes


def register(sub) -> None:
    p = sub.add_parser("train", help="train a learned dynamics model", description=__doc__,
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="dataset: .parquet file, NanoBench directory, bag")
    p.add_argument("--vehicle", default="paper250", help="vehicle name (paper250, crazyflie)")
    p.add_argument("--kind", choices=KINDS, default="discrete",
                   help="the paper's discrete-time model, the continuous-time (PI-MLP) baseline, or a "
                        "baseline of the field: residual_physics (an MLP learns the one-step residual of the "
                        "nominal rigid-body model) or lstm (an LSTM over --history logged steps, trained "
                        "on the --rollout-steps rollout loss; docs/models.md); history_mlp: the discrete "
                        "model that also reads the last --history body rates and inputs (prediction-only)")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    p.add_argument("--epochs", type=int, default=300, help="maximum epochs (the paper: 20000)")
    p.add_argument("--hidden", type=_hidden, default=(64, 32, 32), help="hidden layer widths")
    p.add_argument("--direct", action="store_true", help="predict the next state instead of the increment")
    p.add_argument("--position-update", choices=POSITION_UPDATES, default="euler",
                   help="discrete model: integrate position by explicit Euler p + dt v (the paper's) or "
                        "the trapezoid rule p + dt (v + v')/2; position is not in the loss, so only the "
                        "saved model's header changes")
    p.add_argument("--frame", choices=FRAMES, default="world",
                   help="discrete model: the network sees the world-frame state (the paper's) or the state "
                        "in its heading frame (exactly yaw-equivariant: valid at headings the data lack)")
    p.add_argument("--quaternion-output", choices=("normalised", "raw"), default="normalised",
                   help="discrete model: normalise the predicted quaternion every step, or keep the paper's "
                        "non-unit output R = Q/||q||^2 (Sec. III-A; prediction only: flights refuse it)")
    p.add_argument("--dt", type=float, default=None,
                   help="model step [s] (an integer multiple of the data's period; default: the data's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    p.add_argument("--rollout-steps", type=int, default=0,
                   help="k >= 2 adds a k-step rollout loss; for --kind lstm the horizon of its rollout loss "
                        f"(0: {LSTM_DEFAULT_HORIZON}, the NanoBench metric's 0.5 s at 100 Hz)")
    p.add_argument("--history", type=int, default=10,
                   help="--kind lstm: logged steps read before a prediction; --kind history_mlp: past body "
                        "rates and inputs in the network's input")
    p.add_argument("--window-stride", type=int, default=1,
                   help="--kind lstm or history_mlp, or discrete with --rollout-steps >= 2: train on "
                        "every n-th window "
                        "(a budget knob)")
    p.add_argument("--rollout-weight", type=float, default=1.0)
    p.add_argument("--loss", choices=("mse", "huber", "cauchy"), default="mse",
                   help="one-step loss: the paper's MSE, or a robust loss against outlier labels")
    p.add_argument("--loss-scale", type=float, default=1.0,
                   help="huber/cauchy scale in normalised output units (outputs have unit std)")
    p.add_argument("--input-map", default="none", metavar="{none,identified,FILE}",
                   help="PWM logs only: train on rotor thrusts [N] = the static thrust map of an identified "
                        "physics model (identified: the vehicle's shipped one; FILE: an `almpc identify` "
                        "JSON), so the model takes what the MPC sends; the map is stored in the model file")
    p.add_argument("--motor-state", action="store_true",
                   help="with --input-map: the input is the motor-state estimate (the mapped thrusts through "
                        "the identified input delay and motor lag); prediction-only (the MPC refuses it)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="share of flights held out")
    p.add_argument("--val-filter", default=None, help="hold out the flights whose name/meta contains this")
    p.add_argument("--patience", type=int, default=30, help="early-stopping patience [epochs], 0: off")
    p.add_argument("--acc-cutoff", type=float, default=15.0,
                   help="continuous baseline: low-pass cutoff of the velocities [Hz]")
    p.add_argument("--checkpoint-every", type=int, default=10)
    p.add_argument("--resume", action="store_true",
                   help="continue from <out>.ckpt (same data, vehicle and settings; epochs/patience "
                        "may grow)")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --out/--onnx file, or start over despite a checkpoint")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--onnx", default=None, help="also export the model as ONNX to this path")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON line")
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses

    import numpy as np
    import torch

    from almpc.data.sources import cleaning_summary, format_cleaning, load_flights
    from almpc.io import check_output_file
    from almpc.learning.datasets import check_input_kind, split_flights
    from almpc.learning.offline import NonFiniteLossError, TrainConfig, train
    from almpc.learning.provenance import provenance
    from almpc.models.files import save_model
    from almpc.systems.vehicles import get_vehicle

    # Output paths first: nothing is loaded or trained for a run that could not write its result.
    out = check_output_file(args.out, force=args.force, arg="--out")
    if args.onnx:
        check_output_file(args.onnx, force=args.force, arg="--onnx")
    checkpoint = out.with_name(out.name + ".ckpt")
    if args.resume and not checkpoint.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint {checkpoint} (expected the checkpoint of an "
                                f"interrupted run with this --out)")
    if checkpoint.exists() and not args.resume and not args.force:
        raise ValueError(f"--out: checkpoint {checkpoint} of an unfinished run exists; pass --resume to "
                         f"continue it or --force to start over")
    vehicle = get_vehicle(args.vehicle)
    if args.onnx and args.kind not in ("discrete", "continuous"):
        raise ValueError(f"--onnx: exports the discrete and continuous models only, got --kind {args.kind}")
    rollout_steps = args.rollout_steps or (LSTM_DEFAULT_HORIZON if args.kind == "lstm" else 0)
    config = TrainConfig(kind=args.kind, hidden_sizes=args.hidden, residual=not args.direct,
                         epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr,
                         rollout_steps=rollout_steps, history=args.history,
                         window_stride=args.window_stride, quaternion_output=args.quaternion_output,
                         rollout_weight=args.rollout_weight, patience=args.patience,
                         checkpoint_every=args.checkpoint_every, seed=args.seed, dtype=args.dtype,
                         acc_cutoff_hz=args.acc_cutoff, loss=args.loss, loss_scale=args.loss_scale,
                         frame=args.frame)
    if args.threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {args.threads}")
    if args.kind != "discrete" and args.position_update != "euler":
        raise ValueError(f"--position-update: only the discrete model has one (the other kinds fix their "
                         f"position update), got {args.position_update!r} with --kind {args.kind}")
    torch.set_num_threads(args.threads)
    flights, report = load_flights(args.data, vehicle)
    cleaning = cleaning_summary(report)
    print(format_cleaning(cleaning), file=sys.stderr)
    if not flights:
        raise ValueError(f"--data: no usable flight in {args.data} (see the cleaning report above)")
    input_kind = check_input_kind(flights, vehicle, arg="--data")
    input_map = _input_map(args, vehicle, input_kind)
    if input_map is not None:
        from almpc.learning.datasets import thrust_flights

        flights, input_kind = thrust_flights(flights, input_map), "thrust"
    # The data's median period, rounded to 1 us (logged clocks jitter in the last digits).
    dt = args.dt if args.dt is not None else round(float(np.median([f.dt for f in flights])), 6)
    train_f, val_f = split_flights(flights, val_fraction=args.val_fraction, val_filter=args.val_filter,
                                   rng=args.seed)
    try:
        result = train(train_f, val_f, config, dt=dt, vehicle=vehicle.name, input_kind=input_kind,
                       checkpoint_path=checkpoint, resume=args.resume, keep_checkpoint=True,
                       progress=not args.no_progress and sys.stderr.isatty(),
                       log=lambda s: print(s, file=sys.stderr))
    except NonFiniteLossError as err:
        print(f"almpc train: {err}", file=sys.stderr)
        return 1  # EXIT_FAILED: the run stopped; no model file was written
    except KeyboardInterrupt:
        kept = (f"its checkpoint {checkpoint} is kept: the same command with --resume continues it"
                if checkpoint.is_file() else f"no checkpoint yet (one every {args.checkpoint_every} epochs)")
        print(f"almpc train: interrupted, no model written; {kept}", file=sys.stderr)
        return 130  # EXIT_INTERRUPTED
    unused = result.metrics["unused_train_data"]
    if unused["rows_outside_windows"]:
        print(f"training: {unused['rows_outside_windows']} samples of the training flights are in no "
              f"training window (gaps, runs shorter than a window); flights without any: "
              f"{len(unused['flights_without_window'])}", file=sys.stderr)
    model = result.model
    if input_map is not None:
        model = dataclasses.replace(model, input_map=input_map)
    if args.kind == "discrete":
        # Position is neither an input nor in the loss: the update rule is a header choice.
        model = dataclasses.replace(model, position_update=args.position_update)
    config_record = dataclasses.asdict(config) | {"dt": dt, "val_fraction": args.val_fraction,
                                                  "position_update": args.position_update,
                                                  "val_filter": args.val_filter,
                                                  "input_map": input_map and input_map.to_dict(),
                                                  "train_flights": [f.name for f in train_f],
                                                  "val_flights": [f.name for f in val_f],
                                                  "data_sha256": result.data_sha256}
    save_model(model, out, provenance(data_path=args.data, seed=args.seed, config=config_record,
                                      metrics=result.metrics, command=args.command_line,
                                      extra={"cleaning": cleaning}))
    checkpoint.unlink(missing_ok=True)  # the model is written: the run is finished
    if args.onnx:
        from almpc.models.onnx_export import export_onnx

        export_onnx(model, args.onnx)
    summary = {"out": str(out), "kind": args.kind, "dt": dt, "train_flights": len(train_f),
               "val_flights": len(val_f), **result.metrics,
               "cleaning": {k: cleaning[k] for k in ("files_read", "files_dropped", "rows_read", "rows_kept",
                                                     "rows_dropped")}}
    if args.json:
        print(json.dumps(_strict(summary), allow_nan=False))
    else:
        print(_summary_line(out, args.kind, dt, result.metrics, len(val_f)))
    return 0


def _summary_line(out, kind: str, dt: float, metrics: dict, n_val: int) -> str:
    """The one text line of a finished training; without validation flights it says so instead of
    printing NaN losses and RMSEs."""
    head = f"wrote {out}: {kind}, dt {dt:g} s, {metrics['epochs_run']} epochs"
    one_step = metrics.get("val_one_step") or {}
    if n_val == 0 or "v_rmse" not in one_step:
        return f"{head}, no validation flights (--val-fraction 0): no validation loss or one-step RMSE"
    return (f"{head} (best {metrics['best_epoch']}), val loss {metrics['best_val_loss']:.4g}, "
            f"one-step RMSE v {one_step['v_rmse']:.3g} m/s, w {one_step['w_rmse']:.3g} rad/s")


def _input_map(args, vehicle, input_kind: str):
    """The :class:`~almpc.models.input_map.InputMap` of ``--input-map`` / ``--motor-state`` (None: none)."""
    from pathlib import Path

    choice = args.input_map
    if choice == "none":
        if args.motor_state:
            raise ValueError("--motor-state: needs --input-map identified or FILE (the delay and lag are "
                             "the identified ones)")
        return None
    if input_kind != "pwm":
        raise ValueError(f"--input-map: maps PWM logs to thrusts; the data logs {input_kind!r} inputs "
                         f"(expected 'pwm', or --input-map none)")
    from almpc.learning.identification import load_identified

    if choice == "identified":
        from almpc.models import SHIPPED_DIR

        path = SHIPPED_DIR / f"{vehicle.name}_physics_identified.json"
        if not path.is_file():
            raise ValueError(f"--input-map identified: no identified physics shipped for {vehicle.name!r} "
                             f"(expected {path}); make one with `almpc identify` and pass its FILE")
    else:
        path = Path(choice)
    identified = load_identified(path)
    if identified.base_vehicle.name != vehicle.name:
        raise ValueError(f"--input-map: {path} was identified for {identified.base_vehicle.name!r}, "
                         f"expected {vehicle.name!r}")
    source = f"{'shipped ' if choice == 'identified' else ''}{path.name} (almpc identify)"
    return identified.input_map(motor_state=args.motor_state, source=source)


def _strict(value):
    """``value`` with NaN/inf floats as None (strict JSON: null, never NaN)."""
    import math

    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if hasattr(value, "item"):  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
