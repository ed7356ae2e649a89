"""The paper's Table VI on the real problem: trained networks of the paper's architectures, fed a
recorded flight's MPC inputs, timed per RTI and per whole control step (almpc; acados beside it
when an acados Python is given).

:func:`run_table_vi` does three steps, the first two cached:

1. **Data**: a short collection (:func:`collection`: ``recipe.flights`` flights of the default
   collection plan, evenly spaced over its families and planes, ``recipe.flight_duration`` s each,
   the geometric controller on the simulator, plant seed from ``seed``).
2. **Networks**: each architecture trained on it (:func:`trained_model`: discrete, 50 ms step, heading
   frame, trapezoid position update: the shipped paper250 model's options; ``recipe.epochs`` Adam
   epochs with early stopping, torch seed ``seed``). The timing needs real trained weights (ELU
   activations spread as a trained network's, last layer fitted to data), not a fit to the
   linearised nominal model; these networks are not meant to fly as well as the shipped one, which
   is timed beside them (``include_shipped``). Model files are cached
   (``$ALMPC_CACHE_DIR/table_vi``, keyed by the recipe, the architecture, the seed and the sources
   that decide the data and the training), or passed in (``models``).
3. **Timing**: one recorded replay (:mod:`almpc.benchmarks.replay`; default the transposed parabola,
   body-rate bounds active on nearly every QP after the first 0.15 s) with each network's own last
   layer (:meth:`~almpc.benchmarks.replay.Replay.with_model`), fed solve by solve into a fresh
   :class:`~almpc.control.mpc.MPCSolver`: RTI median/p99 [ms], its split (linearisation = network
   and Jacobians, QP assembly, QP solve), mean IPM iterations and the share of QPs with an active
   bound; then the whole control step on the same replay (:func:`~almpc.benchmarks.replay.
   control_steps`: Nominal and that network's Adaptive controller, alternating in chunks of 50
   steps): median/p99 and the split learner update / UT + weights / MPC. The statistics skip the
   first ``lead_s`` of the flight and then ``warmup`` solves, and cover ``calls`` solves. One core,
   one BLAS thread (the affinity is restored afterwards).

acados stays out of the project's environment (it vendors its own CasADi). With ``acados_python``
(a Python with ``acados`` and ``casadi``, see ``benchmarks/acados_side_by_side.py``'s doc) step 3 is
that script's run instead (the source checkout's ``benchmarks/acados_side_by_side.py``, or
``side_by_side``): the same replay and networks into almpc (its worker, this Python) and acados,
alternating chunk by chunk in one process pair pinned to one core, so the rows carry acados's per
RTI numbers and ``ratio_almpc_over_acados`` of the same run. Without it every row says
``acados: skipped``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

PAPER_ARCHITECTURES = ((64, 64, 32), (128, 64, 32), (128, 128, 64), (256, 128, 128, 64))
SHIPPED = "shipped"
DEFAULT_FLIGHT = "paper250/default/transposed_parabola"
CONTROL_DT = 0.01  # [s] the replays' control period (one solve per step)
CHUNK = 50  # control steps per alternating Nominal / Adaptive chunk (as the acados script)
CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class TrainingRecipe:
    """The short training of each architecture (validated at construction).

    Attributes:
        flights: flights taken from the default collection plan (24), evenly spaced (1-24).
        flight_duration: [s] of each flight (the plan's are 25 s), > 0.
        epochs: maximum Adam epochs (>= 1); patience: early-stopping patience (0: none).
        val_fraction: share of the flights held out for early stopping (0 or a share leaving one
            flight on each side).
    """

    flights: int = 4
    flight_duration: float = 6.0
    epochs: int = 30
    patience: int = 10
    val_fraction: float = 0.25

    def __post_init__(self):
        checks = [("flights", 1 <= self.flights <= 24, "1..24 (the default collection plan)", self.flights),
                  ("flight_duration", self.flight_duration > 0, "> 0 s", self.flight_duration),
                  ("epochs", self.epochs >= 1, ">= 1", self.epochs),
                  ("patience", self.patience >= 0, ">= 0", self.patience),
                  ("val_fraction", 0 <= self.val_fraction < 1
                   and (self.val_fraction == 0 or self.flights >= 2), "in [0, 1), and 0 for one flight",
                   self.val_fraction)]
        for name, ok, expected, got in checks:
            if not ok:
                raise ValueError(f"TrainingRecipe.{name}: expected {expected}, got {got!r}")


QUICK_RECIPE = TrainingRecipe()  # the default: ~10-20 s of collection, seconds of training per network
# benchmarks/table_vi.py's: the whole default collection (24 flights, 10 min) and 40 epochs
FULL_RECIPE = TrainingRecipe(flights=24, flight_duration=25.0, epochs=40, patience=10, val_fraction=0.2)


def arch_name(hidden: Sequence[int]) -> str:
    return "-".join(str(int(h)) for h in hidden)


def _hidden(value, arg: str) -> tuple[int, ...]:
    try:
        hidden = tuple(int(h) for h in value)
    except (TypeError, ValueError):
        hidden = ()
    if not hidden or min(hidden) < 1 or any(int(h) != h for h in value):
        raise ValueError(f"{arg}: expected lists of positive layer widths like [64, 64, 32], got {value!r}")
    return hidden


# ------------------------------------------------------------------------------- data, networks --
def collection(recipe: TrainingRecipe, seed: int):
    """``recipe.flights`` flights of the default paper250 collection plan (evenly spaced), each cut
    to ``recipe.flight_duration`` s, flown by the geometric controller -> list of FlightLog."""
    from almpc.flight.collect import fly_collection
    from almpc.systems.vehicles import PAPER_QUADROTOR
    from almpc.trajectories.collection import collection_plan

    plan = collection_plan(PAPER_QUADROTOR)
    picked = [plan[int(i)] for i in np.linspace(0, len(plan) - 1, recipe.flights).round()]
    picked = [dataclasses.replace(p, duration=min(p.duration, recipe.flight_duration)) for p in picked]
    logged, _ = fly_collection(PAPER_QUADROTOR, picked, seed=seed)
    return logged


def _sources_digest() -> str:
    """The sources that decide the collection and the training (a change: new networks)."""
    import almpc

    root = Path(almpc.__file__).parent
    h = hashlib.sha256()
    for sub in ("sim", "systems", "flight", "control", "trajectories", "data", "learning", "models"):
        for f in sorted((root / sub).rglob("*.py")):
            h.update(f.read_bytes())
    return h.hexdigest()


def cache_dir() -> Path:
    base = os.environ.get("ALMPC_CACHE_DIR")
    return (Path(base) if base else Path.home() / ".cache" / "almpc") / "table_vi"


def model_path(hidden: Sequence[int], recipe: TrainingRecipe, seed: int, cache: Path | None = None) -> Path:
    """Where :func:`trained_model` keeps the network of ``hidden`` (one file per key)."""
    key = json.dumps([CACHE_VERSION, list(hidden), dataclasses.asdict(recipe), seed, _sources_digest()])
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return (cache or cache_dir()) / f"{arch_name(hidden)}_seed{seed}_{digest}.npz"


def trained_models(architectures, recipe: TrainingRecipe = QUICK_RECIPE, seed: int = 0, *,
                   cache: Path | None = None, log: Callable[[str], None] | None = None) -> list[Path]:
    """The model file of each architecture (trained now where not cached; one collection for all)."""
    from almpc.learning.datasets import split_flights
    from almpc.learning.offline import TrainConfig, train
    from almpc.learning.provenance import provenance
    from almpc.models.files import save_model

    archs = [_hidden(a, "architectures") for a in architectures]
    paths = [model_path(h, recipe, seed, cache) for h in archs]
    todo = [(h, p) for h, p in zip(archs, paths, strict=True) if not p.exists()]
    if not todo:
        return paths
    import torch

    t0 = time.perf_counter()
    flights = collection(recipe, seed)
    train_f, val_f = split_flights(flights, val_fraction=recipe.val_fraction, rng=seed)
    _say(log, f"table VI: collected {len(flights)} flights x {recipe.flight_duration:g} s in "
              f"{time.perf_counter() - t0:.1f} s")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for hidden, path in todo:
            t0 = time.perf_counter()
            config = TrainConfig(hidden_sizes=hidden, epochs=recipe.epochs, patience=recipe.patience,
                                 seed=seed, frame="heading")
            result = train(train_f, val_f, config, dt=0.05, vehicle="paper250", input_kind="thrust")
            model = dataclasses.replace(result.model, position_update="trapezoid")
            record = dataclasses.asdict(config) | {"dt": 0.05, "position_update": "trapezoid",
                                                   "recipe": dataclasses.asdict(recipe)}
            path.parent.mkdir(parents=True, exist_ok=True)
            save_model(model, path, provenance(seed=seed, config=record, metrics=result.metrics,
                                               command="almpc.benchmarks.table_vi.trained_models"))
            one = result.metrics.get("val_one_step", {})
            _say(log, f"table VI: trained {arch_name(hidden)} in {time.perf_counter() - t0:.1f} s, "
                      f"{result.metrics['epochs_run']} epochs, one-step v {one.get('v_rmse', math.nan):.3g} "
                      f"m/s, w {one.get('w_rmse', math.nan):.3g} rad/s -> {path}")
    finally:
        torch.set_num_threads(threads)
    return paths


def _say(log, msg: str) -> None:
    if log is not None:
        log(msg)


# ------------------------------------------------------------------------------------- timing --
@contextlib.contextmanager
def pinned(core: int | None = None):
    """This process on one core (default: its last allowed one) and one BLAS/OpenMP thread for the
    block; the affinity and thread pools are restored afterwards (a reused worker process)."""
    from threadpoolctl import threadpool_limits

    before = os.sched_getaffinity(0)
    chosen = sorted(before)[-1] if core is None else int(core)
    if chosen not in before:
        raise ValueError(f"core: expected one of this process's cores {sorted(before)}, got {core}")
    os.sched_setaffinity(0, {chosen})
    try:
        with threadpool_limits(1):
            yield chosen
    finally:
        os.sched_setaffinity(0, before)


def time_almpc(replay, *, stats_from: int, calls: int, qp_backend: str = "auto") -> tuple[dict, dict]:
    """The replay's solves ``0..stats_from + calls - 1`` into a fresh solver, then the whole control
    step (Nominal and the recording's Adaptive with the replay's network, alternating in chunks of
    :data:`CHUNK`) -> ``(summarize_replay row, {"nominal": ..., "adaptive": ...} summarize_control)``,
    statistics over the solves/steps from ``stats_from`` on."""
    from almpc.benchmarks import replay as rp

    K = stats_from + calls
    if K > len(replay):
        raise ValueError(f"calls: the replay has {len(replay)} solves, {stats_from} skipped, got {calls}")
    solver = rp.make_solver(replay, qp_backend=qp_backend)
    mpc = rp.summarize_replay(rp.replay_steps(solver, replay, 0, K), stats_from, replay.spec.label)
    controllers = {n: rp.make_controller_for(replay, n, qp_backend=qp_backend)
                   for n in ("nominal", "adaptive")}
    parts = {n: [] for n in controllers}
    for start in range(0, K, CHUNK):
        for name, ctrl in controllers.items():
            parts[name].append(rp.control_steps(ctrl, replay, start, min(start + CHUNK, K), CONTROL_DT))
    control = {n: rp.summarize_control({k: np.concatenate([c[k] for c in p]) for k in p[0]}, stats_from)
               for n, p in parts.items()}
    return mpc, control


MPC_KEYS = ("rti_ms_median", "rti_ms_p99", "linearize_ms_median", "assembly_ms_median", "qp_ms_median",
            "qp_ipm_iterations_mean", "active_bounds_share", "u0_max_abs_diff")
ACADOS_KEYS = ("rti_ms_median", "rti_ms_p99", "acados_solve_ms_median", "linearize_ms_median",
               "assembly_ms_median", "qp_ms_median", "qp_ipm_iterations_mean")


def table_row(architecture: str, model: str, mpc: dict, control: dict, acados: dict | None,
              acados_note: str) -> dict:
    """One flat row: almpc's RTI statistics, the control-step split [ms] and acados's (or its note)."""
    nominal, adaptive = control["nominal"], control["adaptive"]
    statuses = mpc.get("statuses", {})
    row = {"architecture": architecture, "model": model, "solves": int(mpc["solves"]),
           **{k: float(mpc[k]) for k in MPC_KEYS if k in mpc},
           "non_success": int(sum(v for k, v in statuses.items() if k != "success")),
           "nominal_step_ms_median": nominal["step_ms_median"],
           "adaptive_step_ms_median": adaptive["step_ms_median"],
           "adaptive_step_ms_p99": adaptive["step_ms_p99"],
           "update_ms_median": adaptive["update_ms_median"],
           "unscented_ms_median": adaptive["unscented_ms_median"],
           "mpc_ms_median": adaptive["mpc_ms_median"],
           "adaptive_over_nominal": adaptive["step_ms_median"] / nominal["step_ms_median"]}
    if acados is None:
        row["acados"] = acados_note
    else:
        row["acados"] = "same run"
        row.update({f"acados_{k}": float(acados[k]) for k in ACADOS_KEYS if k in acados})
        row["ratio_almpc_over_acados"] = row["rti_ms_median"] / acados["rti_ms_median"]
        row["ratio_almpc_over_acados_solve"] = row["rti_ms_median"] / acados["acados_solve_ms_median"]
    return row


def _model_label(path) -> str:
    return SHIPPED if path == SHIPPED else f"trained ({Path(path).name})"


def run_table_vi(architectures=PAPER_ARCHITECTURES, calls: int = 300, warmup: int = 30, seed: int = 0, *,
                 include_shipped: bool = True, models: Mapping[str, str | os.PathLike] | None = None,
                 recipe: TrainingRecipe | None = None, flight: str = DEFAULT_FLIGHT, lead_s: float = 0.3,
                 qp_backend: str = "auto", acados_python: str | None = None,
                 side_by_side: str | os.PathLike | None = None, core: int | None = None,
                 cache: Path | None = None, replay_cache: Path | None = None,
                 acados_timeout_s: float | None = None, acados_args: Sequence[str] = (),
                 log: Callable[[str], None] | None = None) -> dict:
    """Table VI in the paper's form (module doc) -> ``{"rows": [one flat row per network], ...}``.

    Args:
        architectures: hidden widths per network (default the paper's four), each trained by
            ``recipe`` (default :data:`QUICK_RECIPE`) unless ``models`` maps its name ("64-64-32") to a
            discrete paper250 model file of those widths and a 50 ms step.
        calls, warmup: timed solves (and control steps) per network, after ``warmup`` untimed ones.
        seed: seed of the collection's plant streams, the flight split and the training.
        include_shipped: a first row for the shipped 64-32-32 model (trained on the full collection).
        flight: the recorded flight (``vehicle/scenario/reference`` as the replays' ``--reference``);
            its duration is ``lead_s + (warmup + calls) x 10 ms``; ``lead_s`` [s] is skipped before the
            warm-up (the transposed parabola's bounds go active after ~0.15 s).
        qp_backend: almpc's QP back end. acados_python: see the module doc; ``side_by_side`` the
            script's path (default: the source checkout's ``benchmarks/acados_side_by_side.py``),
            ``acados_args`` more of its options (e.g. ``["--acados-network", "mx"]``),
            ``acados_timeout_s`` its time limit.
        core: the core to pin to (default the last allowed). cache / replay_cache: model files /
            recorded replays (defaults under ``$ALMPC_CACHE_DIR``). log: ``callable(str)`` for progress.

    Every row: ``architecture``, ``model`` (shipped / trained file), ``solves``, ``rti_ms_median``,
    ``rti_ms_p99``, ``linearize_ms_median``, ``assembly_ms_median``, ``qp_ms_median``,
    ``qp_ipm_iterations_mean``, ``active_bounds_share``, ``u0_max_abs_diff`` (against the recording's
    u0: 0 for the shipped model), ``non_success``, the control step ``nominal_step_ms_median``,
    ``adaptive_step_ms_median``/``_p99``, ``update_ms_median``, ``unscented_ms_median``,
    ``mpc_ms_median``, ``adaptive_over_nominal``, and ``acados`` ("skipped (reason)" or "same run"
    with ``acados_*`` and ``ratio_almpc_over_acados`` = almpc RTI median / acados call median).
    """
    from almpc.benchmarks import replay as rp

    if not (isinstance(calls, int | np.integer) and calls >= 1):
        raise ValueError(f"calls: expected an integer >= 1, got {calls!r}")
    if not (isinstance(warmup, int | np.integer) and warmup >= 0):
        raise ValueError(f"warmup: expected an integer >= 0, got {warmup!r}")
    if not (math.isfinite(lead_s) and lead_s >= 0):
        raise ValueError(f"lead_s: expected >= 0 s, got {lead_s!r}")
    archs = [_hidden(a, "architectures") for a in architectures]
    if not archs and not include_shipped:
        raise ValueError("architectures: expected at least one network (or include_shipped)")
    models = dict(models or {})
    unknown = set(models) - {arch_name(h) for h in archs}
    if unknown:
        raise ValueError(f"models: expected names of the architectures {[arch_name(h) for h in archs]}, "
                         f"got {sorted(unknown)}")
    recipe = QUICK_RECIPE if recipe is None else recipe
    stats_from = round(lead_s / CONTROL_DT) + int(warmup)
    duration = (stats_from + int(calls)) * CONTROL_DT
    (spec,) = rp.parse_flights(flight, duration=duration)
    load = os.getloadavg()
    to_train = [h for h in archs if arch_name(h) not in models]
    trained = dict(zip(map(arch_name, to_train), trained_models(to_train, recipe, seed, cache=cache, log=log),
                       strict=True)) if to_train else {}
    files = [*([SHIPPED] if include_shipped else []),
             *(str(models.get(arch_name(h), trained.get(arch_name(h)))) for h in archs)]
    names = [*(["64-32-32"] if include_shipped else []), *(arch_name(h) for h in archs)]
    acados_note, script = _acados_route(acados_python, side_by_side)
    common = {"acados_args": list(acados_args), "flight": spec.label, "lead_s": lead_s,
              "warmup": int(warmup), "calls": int(calls),
              "seed": seed, "recipe": dataclasses.asdict(recipe), "qp_backend": qp_backend,
              "loadavg_at_start": list(load)}
    if script is None:
        rows, core_used = _time_in_process(files, names, spec, stats_from, calls, qp_backend, core,
                                           replay_cache, acados_note, log)
    else:
        rows, core_used, acados_note = _time_side_by_side(files, names, spec, stats_from, qp_backend, core,
                                                          acados_python, script, acados_timeout_s,
                                                          list(acados_args), log)
    return {"rows": rows, "acados": acados_note, "core": core_used, **common,
            "loadavg_at_end": list(os.getloadavg())}


def _acados_route(acados_python, side_by_side) -> tuple[str, Path | None]:
    """("skipped (reason)", None) or ("", the side-by-side script)."""
    if not acados_python:
        return "skipped (no acados Python given: acados_python)", None
    if not Path(acados_python).exists():
        return f"skipped (acados_python {acados_python} does not exist)", None
    import almpc

    script = Path(side_by_side) if side_by_side else (
        Path(almpc.__file__).resolve().parents[2] / "benchmarks" / "acados_side_by_side.py")
    if not script.is_file():
        return (f"skipped (no {script}: the acados driver is benchmarks/acados_side_by_side.py of a "
                "source checkout)"), None
    return "", script


def _time_in_process(files, names, spec, stats_from, calls, qp_backend, core, replay_cache, note, log):
    from almpc.benchmarks import replay as rp
    from almpc.models.files import load_model

    base = rp.load_or_record(spec, cache=replay_cache, log=log)
    rows = []
    with pinned(core) as chosen:
        for path, name in zip(files, names, strict=True):
            replay = base if path == SHIPPED else base.with_model(load_model(path, kind="discrete"))
            t0 = time.perf_counter()
            mpc, control = time_almpc(replay, stats_from=stats_from, calls=calls, qp_backend=qp_backend)
            rows.append(table_row(name, _model_label(path), mpc, control, None, note))
            _say(log, f"table VI {name}: RTI {mpc['rti_ms_median']:.3f} ms median, Adaptive step "
                      f"{control['adaptive']['step_ms_median']:.3f} ms ({time.perf_counter() - t0:.1f} s)")
    return rows, chosen


def _time_side_by_side(files, names, spec, stats_from, qp_backend, core, acados_python, script, timeout,
                       extra, log):
    """benchmarks/acados_side_by_side.py on the same replay and networks -> (rows, core, note)."""
    cmd = [str(acados_python), str(script), "--almpc-python", sys.executable, "--models", ",".join(files),
           "--reference", f"{spec.vehicle}/{spec.scenario}/{spec.reference}", "--duration",
           f"{spec.duration:.6g}", "--warmup", str(stats_from), "--rounds", "1", "--qp-backend", qp_backend,
           "--json", *(["--core", str(core)] if core is not None else []), *extra]
    _say(log, "+ " + " ".join(cmd))
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        tail = " | ".join(done.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"{script.name} exited {done.returncode}: {tail}")
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    return rows_from_side_by_side(summary, files, names), summary["core"], summary["acados"]


def rows_from_side_by_side(summary: dict, files, names) -> list[dict]:
    """Table VI rows from ``acados_side_by_side.py --json`` of one replay and ``--models`` = ``files``
    (its replays come in the order of the models)."""
    replays = summary["replays"]
    if len(replays) != len(files):
        raise ValueError(f"summary: expected {len(files)} replays (one per model), got {len(replays)}")
    skipped = summary["acados"] if str(summary["acados"]).startswith("skipped") else ""
    backend = summary["qp_backends"][0]
    rows = []
    for rep, path, name in zip(replays, files, names, strict=True):
        mpc = rep["almpc_by_backend"][backend]
        mpc = {**mpc, "solves": rep["rounds"][0]["almpc_by_backend"][backend]["solves"],
               "statuses": rep["rounds"][0]["almpc_by_backend"][backend].get("statuses", {})}
        control = {"nominal": rep["control"][f"nominal[{backend}]"],
                   "adaptive": rep["control"][f"adaptive[{backend}]"]}
        rows.append(table_row(name, _model_label(path), mpc, control, rep["acados"], skipped))
    return rows
