"""The paper's closed-loop experiments, each ``run_<name>(config) -> table`` (markdown + JSON).

==============  ===========================================================================
payload         Fig. 6a / Sec. V-C: six controllers, 75 g on a 0.8 m cable, circle of radius 1 m
mixed_props     Fig. 6b: six controllers, four different propellers, hover at 0.5 m
wind            Fig. 6c: six controllers, gusty wind (peaks near 3 m/s), hover at 0.5 m
ua_ablation     Table V: Static vs Static+UA on the six test trajectories, and Static with the
                UA flight's time-mean weights (control: constant re-weighting vs time variation)
loops           Fig. 5: Static, Static+UA, Static+OL, Adaptive over many loops (per-loop RMSE)
mass_growth     Fig. 8: Static, Adaptive (and with the input-gain lock) on the circle, +25 g every
                10 s (forward error, RMSE and last-layer change per 10 s window)
hyperparams     Tables VII-IX: batch size x learning rate, Adaptive on the Ellipse, RMSE of loops 1, 25, 50
faults          beyond the paper: the six controllers x every fault injector (experiments.faults)
soak            beyond the paper: Adaptive for many minutes, a random fault every ~20 s (experiments.soak)
epistemic       beyond the paper: UA cost with the learner's posterior vs aleatoric-only, each vs its
                constant-weight control (experiments.epistemic)
convergence     beyond the paper: convergence curves, time to the 20 % band and final level of the
                position and forward error after each disturbance (experiments.convergence)
==============  ===========================================================================

Every table row is one flight (seeded); ``rmse_after_m`` is the position RMSE over the second
half of the flight, i.e. after the learners had half the flight to adapt.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from almpc.control.controllers import PAPER_CONTROLLERS
from almpc.flight import FlightRecord, FlightSetup, fly, read_npz
from almpc.flight.record import dumps_strict, json_safe
from almpc.trajectories import TEST_TRAJECTORIES as TEST_SET

PAPER_LEARNER = "sgd"  # the online learner these experiments fly unless told (ExperimentConfig.learner)

# Counter columns of a row (summed over seeds): name -> counter keys of FlightRecord.counters that
# it adds up (a key prefix ending in "_" adds every key with that prefix).
COUNTER_COLUMNS = {
    "n_mpc_failed": ("mpc_",),              # every MPC status but success
    "n_fallback_commands": ("fallback_commands",),
    "n_estimates_rejected": ("estimates_rejected",),
    "n_learner_skipped": ("learner_skipped_",),
    "n_learner_rejected": ("learner_rejected_update",),
    "n_learner_rolled_back": ("learner_rolled_back",),
}


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Shared settings of an experiment run.

    Attributes:
        out: output directory (tables, logs). duration: [s] per flight (None: the experiment's).
        seed: scenario seed. model_path: learned model file (None: the shipped one).
        controllers: subset of the six (None: all the experiment uses). loops: loops for ``loops``
        and ``hyperparams``. save_logs: also write every flight's ``.npz`` log, plot and Parquet
        file under ``<out>/logs/`` (every flight's ``.npz`` is always kept under
        ``<out>/flights/``, written as it completes). resume: reuse the flights under
        ``<out>/flights/`` whose setup equals this run's instead of flying them again.
        seeds: every flight is flown with the scenario seeds ``seed, seed + 1, ...`` (noise, gusts);
        tables report mean and std over them. options: ActiveLearningOptions overrides
        (e.g. ``{"prior_weight": 1e-3}``) applied to every learned controller. guard: False flies
        the paper's raw loop (no estimate guard, ``guard_rails=False``; ``--no-guard``).
        params: keyword arguments of the experiment's ``run_<name>`` (e.g. hyperparams'
        ``batch_sizes``, ``workers``). learner: the online learner of every learned controller;
        None: the experiment's own, :data:`PAPER_LEARNER` (the paper's SGD: these experiments
        reproduce the paper; the library's and ``almpc fly``'s default is ``"kalman"``,
        docs/active_learning.md); ``--learner``.
    """

    out: str = "results"
    duration: float | None = None
    seed: int = 0
    model_path: str | None = None
    controllers: tuple | None = None
    loops: int | None = None
    save_logs: bool = False
    seeds: int = 3
    options: dict = dataclasses.field(default_factory=dict)  # ActiveLearningOptions fields for every flight
    resume: bool = False
    guard: bool = True
    params: dict = dataclasses.field(default_factory=dict)  # run_<name> keyword arguments
    learner: str | None = None

    def __post_init__(self):
        if int(self.seeds) != self.seeds or self.seeds < 1:
            raise ValueError(f"seeds: expected an integer >= 1, got {self.seeds}")
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"duration: expected > 0 s, got {self.duration}")
        if self.controllers is not None:
            bad = [c for c in self.controllers if c not in PAPER_CONTROLLERS]
            if bad:
                raise ValueError(f"controllers: expected names from {PAPER_CONTROLLERS}, got {bad}")
        if self.loops is not None and self.loops < 1:
            raise ValueError(f"loops: expected >= 1, got {self.loops}")
        from almpc.control.controllers import LEARNERS

        if self.learner is not None and self.learner not in LEARNERS:
            raise ValueError(f"learner: expected one of {LEARNERS}, got {self.learner!r}")

    @property
    def flown_learner(self) -> str:
        """The online learner the flights fly: ``options["learner"]``, else ``learner``, else
        :data:`PAPER_LEARNER`."""
        return self.options.get("learner") or self.learner or PAPER_LEARNER


def counter_columns(counters: dict) -> dict:
    """The :data:`COUNTER_COLUMNS` of one flight's counters."""
    out = {}
    for column, keys in COUNTER_COLUMNS.items():
        total = 0
        for key in keys:
            if key.endswith("_"):
                total += sum(v for k, v in counters.items() if k.startswith(key) and k != "mpc_success")
            else:
                total += counters.get(key, 0)
        out[column] = int(total)
    return out


def _row(result: FlightRecord, **extra) -> dict:
    half = result.t[-1] / 2 if len(result.t) else 0.0
    summary = result.summary()
    return {**extra, "controller": result.controller, "scenario": result.scenario,
            "reference": result.reference,
            "position_rmse_m": result.position_rmse_m, "rmse_after_m": result.window_rmse(half),
            "crashed": result.crashed, "crash_reason": result.crash_reason, "flown_s": result.duration_s,
            "status": result.status, "step_ms_median": summary["step_total_ms_median"],
            **counter_columns(result.counters),
            "learner_finite": result.learner_finite,
            # for the JSON: the crash time and every counter by kind (the n_* columns sum them up)
            "crash_time_s": result.crash_time_s, "counters": dict(result.counters)}


def _fly(cfg: ExperimentConfig, model, log_subdir: str = "", **setup) -> FlightRecord:
    """One flight, kept as ``<out>/flights/<log_subdir>/<label>.npz`` the moment it ends (variants of
    one controller would otherwise share a file name); with ``cfg.resume`` a kept flight of the same
    setup is read back instead of flown; with ``cfg.save_logs`` also ``<out>/logs/...`` (Parquet, plot)."""
    options = {**cfg.options, **setup.pop("options", {})}
    if not cfg.guard:  # the paper's raw loop: both guard layers off
        options["guard_rails"] = False
        setup.setdefault("guard_estimates", False)
    setup.setdefault("learner", cfg.learner or PAPER_LEARNER)
    setup = FlightSetup(seed=cfg.seed, model_path=cfg.model_path, options=options, **setup)
    kept = Path(cfg.out) / "flights" / log_subdir / f"{setup.label}.npz"
    digest = _model_digest(setup)
    if cfg.resume and kept.is_file():
        record = read_npz(kept)
        if _same_setup(record.meta, setup, digest):
            return record
    record = fly(setup, model=model)  # Ctrl-C raises FlightInterrupted: the flights kept so far stay
    if digest is not None:  # `model` was loaded from setup.model_path (or the shipped file) by _model
        record.meta["model"] = {**record.meta.get("model", {}), "sha256": digest}
    record.to_npz(kept)
    if cfg.save_logs:
        from almpc.flight import write_record

        write_record(record, Path(cfg.out) / "logs" / log_subdir / setup.label)
    return record


def _model_digest(setup: FlightSetup) -> str | None:
    """SHA-256 of the model file a learned flight uses (None for the nominal controllers)."""
    from almpc.control.controllers import CONTROLLER_SPECS
    from almpc.flight.setup import model_file_digest
    from almpc.systems.vehicles import get_vehicle

    if not CONTROLLER_SPECS[setup.controller].learned:
        return None
    return model_file_digest(get_vehicle(setup.vehicle), setup.model_path)


def _same_setup(meta: dict, setup: FlightSetup, digest: str | None) -> bool:
    """Whether a kept flight's meta was flown with ``setup`` (compared as strict JSON) and the same
    model file bytes (``digest``)."""
    mine = json_safe(setup.as_dict())
    if not all(json_safe(meta.get(k)) == v for k, v in mine.items()):
        return False
    return digest is None or meta.get("model", {}).get("sha256") == digest


def _model(cfg: ExperimentConfig, needs: bool):
    if not needs:
        return None
    from almpc.flight.setup import load_learned_model
    from almpc.systems.vehicles import PAPER_QUADROTOR

    return load_learned_model(PAPER_QUADROTOR, cfg.model_path)


def _controllers(cfg: ExperimentConfig, default) -> tuple:
    return tuple(c for c in default if cfg.controllers is None or c in cfg.controllers)


def _six_controllers(cfg, scenario, reference, duration, altitude=None) -> list[dict]:
    names = _controllers(cfg, PAPER_CONTROLLERS)
    model = _model(cfg, any(n not in ("nominal", "nominal_l1") for n in names))
    return [_row(_fly(cfg, model, controller=n, scenario=scenario, reference=reference, duration=duration,
                      altitude=altitude)) for n in names]


def run_payload(cfg: ExperimentConfig) -> list[dict]:
    return _six_controllers(cfg, "payload", "circle", cfg.duration or 30.0)


def run_mixed_props(cfg: ExperimentConfig) -> list[dict]:
    return _six_controllers(cfg, "mixed_props", "hover", cfg.duration or 20.0, altitude=0.5)


def run_wind(cfg: ExperimentConfig) -> list[dict]:
    return _six_controllers(cfg, "wind_gust", "hover", cfg.duration or 30.0, altitude=0.5)


def run_trajectories(cfg: ExperimentConfig) -> list[dict]:
    """Tables II-III: the six controllers on each of the six test trajectories (default scenario,
    the ramp + ``loops`` loops, 1 by default)."""
    loops = cfg.loops or 1
    rows = []
    for reference in TEST_SET:
        rows += _six_controllers(cfg, "default", reference, cfg.duration or _loop_duration(reference, loops))
    return rows


def _loop_duration(reference: str, loops: int) -> float:
    from almpc.trajectories import get_reference

    ref = get_reference(reference)
    return float(ref.duration(loops)) if hasattr(ref, "duration") else loops * float(ref.period)


# Table V variants: (label, controller, options). The paper leaves the UT prior and the
# weight normalisation open; "relative" divides each predicted variance by the prior's,
# "raw" is the paper's 1/var (both balanced to keep det Q_x); "isotropic" is a prior of 1e-2 on
# every tangent component instead of the estimator's noise.
UA_VARIANTS = (
    ("static", "static", {}),
    ("ua_relative", "static_ua", {"ua_relative": True}),
    ("ua_raw", "static_ua", {"ua_relative": False}),
    ("ua_relative_isotropic", "static_ua", {"ua_relative": True, "estimate_std": (1e-2,) * 4}),
)


FIXED_SUFFIX = "_fixed_weights"


def time_mean_state_weights(result: FlightRecord) -> tuple:
    """Arithmetic time-mean ``(13,)`` of a flight's logged state weights (steps with finite weights).

    The log holds stage 0's row of the ``(N+1, 13)`` stage weights. The QP ignores stage 0 (``x_0``
    is fixed), but ActiveLearningMPC's stages share one base Q_x (no terminal weights) and UA scales
    every stage by the same per-component ratio, so this row equals the weights of stages 1..N, the
    ones the MPC uses (tested). Arithmetic: the cost is linear in the weights, so this constant Q_x
    gives the same time-averaged cost as the UA weights for the same errors.
    """
    w = np.asarray(result.state_weights, float)
    w = w[np.all(np.isfinite(w), axis=1)] if w.ndim == 2 else w[:0]
    if not len(w):
        raise ValueError(f"state_weights: the {result.controller!r} flight logged no finite weights")
    return tuple(float(v) for v in w.mean(axis=0))


def run_ua_ablation(cfg: ExperimentConfig) -> list[dict]:
    """Table V. After every Static+UA flight, its control: Static with ``fixed_state_weights`` = the
    time-mean of that flight's weights (same seed and trajectory; row ``<variant>_fixed_weights``)."""
    variants = [v for v in UA_VARIANTS if cfg.controllers is None or v[1] in cfg.controllers]
    model = _model(cfg, True)
    loops = cfg.loops or 1
    rows = []
    for reference in TEST_SET:
        duration = cfg.duration or _loop_duration(reference, loops)
        flight = dict(scenario="default", reference=reference, duration=duration)
        for label, name, options in variants:
            control = "static" if name == "static_ua" else None
            rows += fly_with_control(cfg, model, label, name, options, control, log_subdir=label,
                                     weights_column=True, **flight)
    return rows


def fly_with_control(cfg: ExperimentConfig, model, variant: str, controller: str, options: dict,
                     control: str | None, *, control_options: dict | None = None, log_subdir: str,
                     row_fields: dict | None = None, weights_column: bool = False, **flight) -> list[dict]:
    """The row of one flight (``controller`` with ``options``, row ``variant``, kept under
    ``log_subdir``) and, when ``control`` names a controller, the row of its constant-weight control
    (Table V's control run): ``control`` with ``control_options`` and ``fixed_state_weights`` = the
    time-mean of the flight's logged weights (of the part flown if it crashed), same seed and
    ``flight`` (:class:`FlightSetup` fields), row ``<variant>_fixed_weights`` kept under
    ``<log_subdir>_fixed_weights``. Both rows carry ``row_fields``; with ``weights_column`` the
    control's also ``fixed_state_weights``."""
    fields = row_fields or {}
    result = _fly(cfg, model, log_subdir=log_subdir, controller=controller, options=options, **flight)
    rows = [_row(result, variant=variant, **fields)]
    if control is None:
        return rows
    weights = time_mean_state_weights(result)
    flown = _fly(cfg, model, log_subdir=log_subdir + FIXED_SUFFIX, controller=control,
                 options={**(control_options or {}), "fixed_state_weights": weights}, **flight)
    extra = {"fixed_state_weights": list(weights)} if weights_column else {}
    rows.append(_row(flown, variant=variant + FIXED_SUFFIX, **fields, **extra))
    return rows


def _beats(a: dict, b: dict) -> bool:
    """Aggregated row ``a`` beats ``b``: fewer crashed seeds, or as many and a lower mean RMSE."""
    return a["crashed"] < b["crashed"] or (a["crashed"] == b["crashed"]
                                           and a["position_rmse_m"] < b["position_rmse_m"])


def _cell(row: dict, static: dict | None) -> str:
    text = f"{_fmt(row['position_rmse_m'])} ± {_fmt(row['position_rmse_m_std'])}"
    if static is not None and static["position_rmse_m"] > 0:
        text += f" ({100 * (row['position_rmse_m'] / static['position_rmse_m'] - 1):+.0f} %)"
    if row["crashed"]:
        text += f", crashed {row['crashed']}/{row['seeds']}"
    return text


def variant_table(rows: list[dict], key: str, heading: str) -> tuple[dict, list, list[str]]:
    """Aggregated rows grouped as ``{row[key]: {variant: row}}``, the variants in order of appearance,
    and the markdown lines of one line per group (column ``heading``), one column per variant
    (position RMSE [m] mean ± std, change vs Static, crashes)."""
    groups: dict[str, dict] = {}
    for r in rows:
        groups.setdefault(r[key], {})[r["variant"]] = r
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    lines = [f"| {heading} | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for name, cells in groups.items():
        static = cells.get("static")
        texts = [_cell(cells[v], None if v == "static" else static) if v in cells else "" for v in variants]
        lines.append(f"| {name} | " + " | ".join(texts) + " |")
    return groups, variants, lines


def ua_ablation_table(rows: list[dict]) -> str:
    """Aggregated ``run_ua_ablation`` rows as Table V: one line per trajectory, one column per variant
    (position RMSE [m] mean ± std, change vs Static), then the win counts vs Static and vs the control."""
    by_ref, variants, lines = variant_table(rows, "reference", "trajectory")
    wins = []
    for v in variants:
        # every variant vs Static; a UA variant also vs its own fixed-weights control
        others = [o for o in ("static", v + FIXED_SUFFIX) if o != v and o in variants]
        counts = [f"{sum(_beats(c[v], c[o]) for c in by_ref.values() if v in c and o in c)}/{len(by_ref)} "
                  f"vs {o}" for o in others]
        wins.append(", ".join(counts))
    lines.append("| **beats** | " + " | ".join(wins) + " |")
    return "\n".join(lines) + "\n"


def _per_loop_rmse(result: FlightRecord, period: float, ramp: float, loops: int) -> list[float]:
    return [result.window_rmse(ramp + i * period, ramp + (i + 1) * period) for i in range(loops)]


def run_loops(cfg: ExperimentConfig) -> list[dict]:
    from almpc.trajectories import get_reference

    names = _controllers(cfg, ("static", "static_ua", "static_ol", "adaptive"))
    model = _model(cfg, True)
    loops = cfg.loops or 5
    rows = []
    for reference in ("warped_ellipse", "lemniscate"):
        ref = get_reference(reference)
        ramp = float(getattr(ref, "ramp_time", 0.0))
        duration = cfg.duration or _loop_duration(reference, loops)
        for n in names:
            r = _fly(cfg, model, controller=n, scenario="default", reference=reference, duration=duration)
            per_loop = _per_loop_rmse(r, float(ref.period), ramp, loops)
            rows.append(_row(r, loop_rmse_m=per_loop, first_loop_rmse_m=per_loop[0],
                             last_loop_rmse_m=per_loop[-1]))
    return rows


# Fig. 8 variants: (label, controller, options). "adaptive_gain_lock" is Adaptive with the SGD
# input-gain lock (beyond the paper): without it the online learner drifts the model's
# collective-thrust gain as it absorbs each added mass, which crashes Adaptive at +150 g
# (docs/active_learning.md, "Mass growth").
MASS_GROWTH_VARIANTS = (
    ("static", "static", {}),
    ("adaptive", "adaptive", {}),
    ("adaptive_gain_lock", "adaptive", {"gain_lock": "collective"}),
)


def _window_means(r: FlightRecord, values: np.ndarray, windows: int) -> list[float]:
    """Mean of a per-step log ``values (T,)`` over each 10 s window (NaN where none is finite)."""
    out = []
    for i in range(windows):
        v = values[(r.t >= 10 * i) & (r.t < 10 * (i + 1))]
        v = v[np.isfinite(v)]
        out.append(float(np.mean(v)) if v.size else float("nan"))
    return out


def run_mass_growth(cfg: ExperimentConfig) -> list[dict]:
    """Fig. 8: Static, Adaptive and Adaptive with the input-gain lock on the circle, +25 g every
    10 s; per 10 s window: forward error, position RMSE and ``||theta - theta_0||``."""
    variants = [v for v in MASS_GROWTH_VARIANTS if cfg.controllers is None or v[1] in cfg.controllers]
    model = _model(cfg, True)
    duration = cfg.duration or 70.0
    rows = []
    for label, name, options in variants:
        r = _fly(cfg, model, log_subdir=label, controller=name, scenario="mass_growth", reference="circle",
                 duration=duration, options=options)
        windows = int(math.ceil(r.duration_s / 10.0))
        drift = r.extras.get("last_layer_change", np.full(len(r.t), np.nan))
        rows.append(_row(r, variant=label, forward_error_per_10s=_window_means(r, r.forward_error, windows),
                         rmse_per_10s_m=[r.window_rmse(10 * i, 10 * (i + 1)) for i in range(windows)],
                         last_layer_change_per_10s=_window_means(r, drift, windows)))
    return rows


PAPER_BATCH_SIZES = (1, 10, 20, 40)
PAPER_LEARNING_RATES = (2e-1, 2e-3, 2e-5, 2e-7)
PAPER_LOOPS = (1, 25, 50)
# Tables VII-IX (RMSE [m] of loop k; None: crash), [k][batch size][lr] as in the paper
PAPER_HYPERPARAM_TABLES = {
    1: {1: (None, None, 0.44, 0.38), 10: (1.22, 0.19, 0.10, 0.34), 20: (0.95, 0.25, 0.11, 0.31),
        40: (0.52, 0.31, 0.18, 0.33)},
    25: {1: (None, None, 0.36, 0.39), 10: (None, 0.17, 0.06, 0.31), 20: (0.92, 0.21, 0.03, 0.22),
         40: (0.68, 0.08, 0.09, 0.36)},
    50: {1: (None, None, 0.27, 0.38), 10: (None, 0.09, 0.07, 0.31), 20: (1.01, 0.16, 0.04, 0.21),
         40: (0.95, 0.12, 0.03, 0.37)},
}


def _check_grid(batch_sizes, learning_rates, loops) -> tuple:
    batch_sizes, learning_rates, loops = tuple(batch_sizes), tuple(learning_rates), tuple(sorted(set(loops)))
    if not batch_sizes or any(int(b) != b or b < 1 for b in batch_sizes):
        raise ValueError(f"batch_sizes: expected integers >= 1, got {batch_sizes}")
    if not learning_rates or any(not (math.isfinite(lr) and lr > 0) for lr in learning_rates):
        raise ValueError(f"lrs: expected finite learning rates > 0, got {learning_rates}")
    if not loops or any(int(k) != k or k < 1 for k in loops):
        raise ValueError(f"loops: expected integers >= 1 (e.g. 1,25,50), got {loops}")
    return tuple(int(b) for b in batch_sizes), tuple(float(lr) for lr in learning_rates), \
        tuple(int(k) for k in loops)


def run_hyperparams(cfg: ExperimentConfig, batch_sizes=PAPER_BATCH_SIZES, learning_rates=PAPER_LEARNING_RATES,
                    loops=PAPER_LOOPS, workers: int = 1) -> list[dict]:
    """Tables VII-IX: Adaptive on the Ellipse (default scenario) for every batch size x learning rate,
    one flight of ``max(loops)`` loops per cell (after the ramp); ``rmse_loop_<k>_m`` is the RMSE of
    loop k (NaN when the flight crashed before loop k ended: a "crash" cell of table k).
    ``workers`` cells fly in parallel; each is kept as it completes (``cfg.resume`` reads it back)."""
    from almpc.experiments.pool import map_cells
    from almpc.trajectories import get_reference

    batch_sizes, learning_rates, loops = _check_grid(batch_sizes, learning_rates, loops)
    learner = cfg.flown_learner
    if learner != "sgd":  # the grid's B and lr are SGD's: another learner would fly one cell N times
        raise ValueError(f"--learner: the hyperparams grid varies the sgd learner's batch size and learning "
                         f"rate; the {learner} learner uses neither, got {learner!r}")
    ref = get_reference("ellipse")
    ramp, period = float(getattr(ref, "ramp_time", 0.0)), float(ref.period)
    duration = cfg.duration or _loop_duration("ellipse", max(loops))
    grid = [(B, lr) for B in batch_sizes for lr in learning_rates]
    # one kept file per cell (the label names only controller, scenario, reference and seed)
    cells = [(cfg, dict(controller="adaptive", scenario="default", reference="ellipse", duration=duration,
                        batch_size=B, lr=lr, log_subdir=f"hyperparams/B{B}_lr{lr:g}")) for B, lr in grid]
    rows = []
    for (B, lr), r in zip(grid, map_cells(cells, workers), strict=True):
        flown = r.duration_s if r.completed else (r.crash_time_s or 0.0)
        per_loop = {}
        for k in loops:
            end = ramp + k * period
            whole = r.completed or flown >= end - 1e-9
            per_loop[f"rmse_loop_{k}_m"] = r.window_rmse(end - period, end) if whole else math.nan
            per_loop[f"count_crashed_by_loop_{k}"] = int(not whole)
        rows.append(_row(r, batch_size=B, lr=lr, **per_loop))
    return rows


def _grid_cell(row: dict | None, k: int) -> str:
    if row is None:
        return ""
    crashed, n = row.get(f"count_crashed_by_loop_{k}", 0), row["seeds"]
    if crashed == n:
        return "crash"
    value = f"{row[f'rmse_loop_{k}_m']:.2f}"
    return value if not crashed else f"{value}, crash {crashed}/{n}"


def hyperparam_grids(rows: list[dict], paper: bool = True) -> str:
    """Aggregated ``run_hyperparams`` rows as the paper's Tables VII-IX: one grid per loop k (batch
    size down, learning rate across), "crash" where every seed crashed before loop k ended (a value
    and "crash c/n" where some did; the value is the mean over the seeds that flew loop k); with
    ``paper``, the paper's cell after ours where the grid is the paper's."""
    if not rows:
        return "(no rows)\n"
    loops = sorted(int(key[len("rmse_loop_"):-2]) for key in rows[0] if key.startswith("rmse_loop_")
                   and key.endswith("_m"))
    sizes = list(dict.fromkeys(r["batch_size"] for r in rows))
    lrs = list(dict.fromkeys(r["lr"] for r in rows))
    cells = {(r["batch_size"], r["lr"]): r for r in rows}
    out = []
    for k in loops:
        table = PAPER_HYPERPARAM_TABLES.get(k) if paper else None
        lines = [f"**RMSE [m] of loop {k}**" + (" (ours / paper)" if table else ""), "",
                 "| B \\ lr | " + " | ".join(f"{lr:g}" for lr in lrs) + " |", "|---|" + "---|" * len(lrs)]
        for B in sizes:
            texts = []
            for lr in lrs:
                text = _grid_cell(cells.get((B, lr)), k)
                theirs = _paper_cell(table, B, lr)
                texts.append(text if theirs is None else f"{text} / {theirs}")
            lines.append(f"| {B} | " + " | ".join(texts) + " |")
        crash_cells = sum("crash" in _grid_cell(c, k) for c in cells.values())
        lines.append(f"\ncells with a crash: {crash_cells} of {len(cells)}"
                     + (f" (paper: {_paper_crashes(table, sizes, lrs)})" if table else ""))
        out.append("\n".join(lines) + "\n")
    return "\n".join(out)


def _paper_cell(table, B, lr):
    if table is None or B not in table or not any(math.isclose(lr, p) for p in PAPER_LEARNING_RATES):
        return None
    value = table[B][[math.isclose(lr, p) for p in PAPER_LEARNING_RATES].index(True)]
    return "crash" if value is None else f"{value:.2f}"


def _paper_crashes(table, sizes, lrs) -> int:
    return sum(_paper_cell(table, B, lr) == "crash" for B in sizes for lr in lrs)


def run_faults(cfg: ExperimentConfig, **kw) -> list[dict]:
    """The six controllers x every fault on hover and the circle (``experiments.faults``)."""
    from almpc.experiments.faults import run_faults as run

    return run(cfg, **kw)


def run_soak(cfg: ExperimentConfig, **kw) -> list[dict]:
    """Adaptive for ``minutes`` simulated minutes, a random fault every ~20 s (``experiments.soak``)."""
    from almpc.experiments.soak import run_soak as run

    return run(cfg, **kw)


def run_convergence(cfg: ExperimentConfig, **kw) -> list[dict]:
    """Convergence curves and times per disturbance scenario (``experiments.convergence``)."""
    from almpc.experiments.convergence import run_convergence as run

    return run(cfg, **kw)


def run_epistemic(cfg: ExperimentConfig, **kw) -> list[dict]:
    """Aleatoric-only vs aleatoric+epistemic UA cost and their constant-weight controls
    (``experiments.epistemic``)."""
    from almpc.experiments.epistemic import run_epistemic as run

    return run(cfg, **kw)


def _epistemic_table(rows):
    from almpc.experiments.epistemic import epistemic_table

    return epistemic_table(rows)


def _convergence_table(rows):
    from almpc.experiments.convergence import convergence_table

    return convergence_table(rows)


def _convergence_figures(cfg, per_seed, rows):
    from almpc.experiments.convergence import convergence_figures

    return convergence_figures(cfg, per_seed, rows)


def _faults_table(rows):
    from almpc.experiments.faults import faults_table

    return faults_table(rows)


def _soak_table(rows):
    from almpc.experiments.soak import soak_summary

    return soak_summary(rows)


EXPERIMENTS = {
    "payload": run_payload, "mixed_props": run_mixed_props, "wind": run_wind, "ua_ablation": run_ua_ablation,
    "loops": run_loops, "mass_growth": run_mass_growth, "hyperparams": run_hyperparams,
    "trajectories": run_trajectories, "faults": run_faults, "soak": run_soak, "convergence": run_convergence,
    "epistemic": run_epistemic,
}
EXPERIMENT_NAMES = tuple(EXPERIMENTS)
# Extra markdown of an experiment's aggregated rows, after its mean ± std table.
SUMMARIES = {"ua_ablation": ua_ablation_table, "hyperparams": hyperparam_grids, "faults": _faults_table,
             "soak": _soak_table, "convergence": _convergence_table, "epistemic": _epistemic_table}
# Figures of an experiment, drawn once after every seed: (cfg, per-seed rows, aggregated rows) ->
# markdown (image links) appended to its table.
FIGURES = {"convergence": _convergence_figures}


def _fmt(value) -> str:
    if value is None:  # a number that was NaN, read back from strict JSON
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "n/a" if not math.isfinite(value) else f"{value:.4g}"
    if isinstance(value, list):
        return " ".join(_fmt(v) for v in value)
    return str(value)


def markdown_table(rows: list[dict], columns: tuple | None = None) -> str:
    if not rows:
        return "(no rows)\n"
    columns = columns or tuple(k for k in rows[0] if k not in ("crash_reason",))
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# Columns averaged over every seed where finite, not only the completed ones: the RMSE of loop k is
# NaN for a flight that crashed before loop k ended and the same measurement for every flight that
# flew it (hyperparams' tables).
_OVER_FLOWN = ("rmse_loop_",)
# Columns that identify a row (everything else that is a number is averaged over seeds).
_KEY_COLUMNS = ("variant", "case", "batch_size", "lr", "controller", "scenario", "reference")
# Text columns kept through the aggregation: as they are where every seed has the same, else per seed
# (the soak's faults of each minute: each seed draws its own schedule).
_TEXT_COLUMNS = ("faults",)


def aggregate_seeds(rows_per_seed: list[list[dict]]) -> list[dict]:
    """One row per key (same order as the first seed's), never a silent mix of outcomes:

    - ``seeds``, ``crashed`` (seeds that crashed), ``completed`` (seeds that flew to the end),
      ``learner_nonfinite`` (seeds whose learner ended non-finite), ``crash_reasons``,
      ``crash_times_s`` (the crashed seeds' crash times, in seed order);
    - ``counters`` (every counter by kind, JSON only) -> summed over every seed (``*_longest_run``:
      the longest);
    - numbers -> ``<col>`` mean and ``<col>_std`` over the *completed* flights only (NaN when none
      completed: a crashed flight's RMSE covers a shorter, different flight);
    - lists -> element-wise mean over the completed flights;
    - counters (``n_*``, :data:`COUNTER_COLUMNS`, and ``count_*``) -> summed over every seed;
    - ``rmse_loop_*`` (:data:`_OVER_FLOWN`) -> mean and std over every seed where finite;
    - :data:`_TEXT_COLUMNS` -> the text where every seed has the same, else ``"seed 1: ...; seed 2: ..."``
      (1-based, in the order of ``rows_per_seed``); other text is dropped.
    """
    out = []
    for i, first in enumerate(rows_per_seed[0]):
        group = [rows[i] for rows in rows_per_seed]
        done = [r for r in group if r.get("status", "crashed" if r["crashed"] else "completed")
                == "completed"]
        row = {k: first[k] for k in _KEY_COLUMNS if k in first}
        row["seeds"] = len(group)
        row["crashed"] = int(sum(bool(r["crashed"]) for r in group))
        row["completed"] = len(done)
        row["learner_nonfinite"] = int(sum(r.get("learner_finite") is False for r in group))
        for key, value in first.items():
            if key in row or key in ("crash_reason", "status", "learner_finite", "crash_time_s", "counters"):
                continue
            if value is None:  # a number that was NaN (strict JSON writes null): take its kind from a seed
                value = next((r[key] for r in group if r.get(key) is not None), math.nan)
            if key in COUNTER_COLUMNS or key.startswith("count_"):
                row[key] = int(sum(r.get(key, 0) for r in group))
            elif key.startswith(_OVER_FLOWN):
                values = [r[key] for r in group]
                row[key], row[f"{key}_std"] = _mean(values), _std(values)
            elif key in _TEXT_COLUMNS:
                texts = [r.get(key) or "" for r in group]
                row[key] = texts[0] if len(set(texts)) == 1 else \
                    "; ".join(f"seed {j + 1}: {t or '-'}" for j, t in enumerate(texts))
            elif isinstance(value, list):
                columns = list(zip(*[r[key] for r in done], strict=True)) if done else [() for _ in value]
                row[key] = [_mean(c) for c in columns]
            elif isinstance(value, int | float) and not isinstance(value, bool):
                values = [r[key] for r in done]
                row[key], row[f"{key}_std"] = _mean(values), _std(values)
        row["crash_reasons"] = sorted({r["crash_reason"] for r in group if r["crash_reason"]})
        if "crash_time_s" in first:
            row["crash_times_s"] = [r["crash_time_s"] for r in group if r.get("crash_time_s") is not None]
        if "counters" in first:
            row["counters"] = _sum_counters([r.get("counters", {}) for r in group])
        out.append(row)
    return out


def _sum_counters(per_seed: list[dict]) -> dict:
    """Counters summed over seeds; a ``*_longest_run`` is the longest of any seed."""
    keys = list(dict.fromkeys(k for counters in per_seed for k in counters))
    return {k: int((max if k.endswith("_longest_run") else sum)(c.get(k, 0) for c in per_seed)) for k in keys}


def _mean(values) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.mean(v)) if v.size else float("nan")


def _std(values) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.std(v)) if v.size else float("nan")


def _display_columns(rows: list[dict]) -> tuple:
    """Keys, then ``mean +- std`` pairs, outcome counts, failure counters, then lists; per-seed
    detail stays in the JSON."""
    first = rows[0]
    keys = [k for k in _KEY_COLUMNS if k in first]
    means = [k for k in first if f"{k}_std" in first]
    counters = [k for k in COUNTER_COLUMNS if k in first]
    lists = [k for k in first if isinstance(first[k], list) and k not in ("crash_reasons", "crash_times_s")]
    return (*keys, *means, "crashed", "completed", "seeds", "learner_nonfinite", *counters, *lists)


def markdown_mean_std(rows: list[dict]) -> str:
    """Markdown of aggregated rows: numbers as ``mean ± std``."""
    if not rows:
        return "(no rows)\n"
    columns = _display_columns(rows)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = []
        for c in columns:
            if f"{c}_std" in r:
                cells.append(f"{_fmt(r[c])} ± {_fmt(r[c + '_std'])}")
            else:
                cells.append(_fmt(r.get(c, "")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


AGGREGATION_NOTE = ("Numbers are mean ± std over the *completed* flights (`completed` of `seeds`); "
                    "`crashed` counts the seeds that crashed; `n_*` are failure counters summed over "
                    "every seed (MPC solves that did not succeed, fallback commands, rejected estimates, "
                    "skipped / rejected / rolled-back learner updates; docs/flight.md); the JSON has "
                    "every counter by kind (`counters`) and the crash times (`crash_times_s`).")


def run_experiment(name: str, cfg: ExperimentConfig) -> tuple[list[dict], Path]:
    """Run one experiment over ``cfg.seeds`` seeds; writes ``<out>/<name>.md`` (mean ± std) and
    ``<out>/<name>.json`` (aggregated and per-seed rows); returns the aggregated rows and md path."""
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment: expected one of {EXPERIMENT_NAMES}, got {name!r}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    per_seed = [EXPERIMENTS[name](dataclasses.replace(cfg, seed=cfg.seed + i), **cfg.params)
                for i in range(cfg.seeds)]
    rows = aggregate_seeds(per_seed)
    wall = time.perf_counter() - t0
    md = out / f"{name}.md"
    summary = f"\n{SUMMARIES[name](rows)}" if name in SUMMARIES else ""
    figures = f"\n{FIGURES[name](cfg, per_seed, rows)}" if name in FIGURES else ""
    md.write_text(f"# {name}\n\n{EXPERIMENTS[name].__doc__ or ''}\nconfig: `{dataclasses.asdict(cfg)}`, "
                  f"wall time {wall:.0f} s\n\n{AGGREGATION_NOTE}\n\n{markdown_mean_std(rows)}{summary}"
                  f"{figures}")
    (out / f"{name}.json").write_text(dumps_strict({"experiment": name, "config": dataclasses.asdict(cfg),
                                                    "wall_s": wall, "rows": rows, "per_seed": per_seed},
                                                   indent=1))
    return rows, md
