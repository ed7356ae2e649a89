"""The report's sections: which experiment of :mod:`almpc.experiments.paper` each one runs, with which
settings in quick and full mode, and how it is split into tasks.

A section runs its experiment function once per seed (``ExperimentConfig(seed=first + i)``), exactly as
``almpc experiment NAME`` does, with one difference: every flight the function asks for goes through
the :class:`~almpc.reproduce.engine.Engine` (cache, then the executor) instead of being flown in this
process. The experiment's own code builds the setups and the rows, so the per-seed rows are those of
``almpc experiment NAME`` with the same settings (tested). Seeds and sections run concurrently, one
driver thread each; each thread blocks while its flight runs on a Ray worker.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import threading
import time
from pathlib import Path

from almpc.experiments import paper

# name -> (paper item, title, experiment name, quick settings, full settings). Settings are
# ExperimentConfig fields; full mode is `almpc experiment NAME`'s defaults (3 seeds).
SECTIONS = {
    "payload": ("Fig. 6a", "Payload transportation", "payload", {"seeds": 1, "duration": 12.0}, {}),
    "mixed_props": ("Fig. 6b", "Mixed propellers", "mixed_props", {"seeds": 1, "duration": 10.0}, {}),
    "wind": ("Fig. 6c", "Wind disturbance", "wind", {"seeds": 1, "duration": 12.0}, {}),
    "trajectories": ("Fig. 4", "The six test trajectories", "trajectories", {"seeds": 1}, {}),
    "ua_ablation": ("Table V", "Uncertainty awareness in simulation", "ua_ablation",
                    {"seeds": 1, "duration": 6.0}, {}),
    "loops": ("Fig. 5", "Cumulative RMSE over loops", "loops", {"seeds": 1, "loops": 3}, {"loops": 10}),
    "mass_growth": ("Fig. 8", "Mass growing by 25 g every 10 s", "mass_growth",
                    {"seeds": 1, "duration": 40.0}, {}),
    "hyperparams": ("Tables VII-IX", "Batch size x learning rate", "hyperparams",
                    {"seeds": 1, "params": {"batch_sizes": (10, 40), "learning_rates": (2e-3, 2e-5),
                                            "loops": (1, 3)}}, {}),  # full: the paper's 4 x 4 grid, 1/25/50
    "wind_line": ("Fig. 7", "Wind gusts while flying a line", "wind_line", {"seeds": 1, "duration": 20.0},
                  {"duration": 40.0}),
    "table_iv": ("Table IV", "Prediction on the test trajectories (simulated flights)", "table_iv",
                 {"seeds": 1, "duration": 10.0}, {"duration": 20.0}),
    "table_iv_real": ("Table IV", "Prediction on real flights (NanoBench Crazyflie)", "table_iv_real",
                      {"seeds": 1, "params": {"per_family": 1, "horizons": (0.1, 0.5)}},
                      {"seeds": 1, "params": {"horizons": (0.1, 0.5, 1.0)}}),
    "table_vi": ("Table VI", "Computation time per architecture", "table_vi",
                 {"seeds": 1, "params": {"calls": 40, "warmup": 10}},
                 {"params": {"calls": 300, "warmup": 30}}),
    "faults": ("beyond the paper", "Faults: the six controllers x injected faults", "faults",
               {"seeds": 1, "duration": 8.0,
                "params": {"faults": ("nan_burst", "frozen_estimate", "rotor_loss"),
                           "references": ("hover",)}},
               {}),
    "soak": ("beyond the paper", "Soak: Adaptive for many minutes, a fault every ~20 s", "soak",
             {"seeds": 1, "params": {"minutes": 0.5, "minute_s": 10.0, "fault_every": 10.0}},
             {"seeds": 1, "params": {"minutes": 30.0}}),
    "study": ("beyond the paper", "Robust losses and data size, leave one family out (NanoBench)", "study",
              {"seeds": 1, "params": {"families": ("circle",), "variants": ("mse", "cauchy_c1"), "epochs": 3,
                                      "patience": 1, "per_family": 2}},
              {"params": {"variants": ("mse", "huber_c1", "cauchy_c1", "discrete_f0.25", "discrete_f0.5",
                                       "continuous_f0.25", "continuous_f0.5", "continuous_f1")}}),
    # full: docs/beyond_paper.md's run (all six families, 300 epochs, patience 30, seed 0; --seeds N for more)
    "study_heading": ("beyond the paper", "Heading vs world frame, leave one family out (NanoBench)",
                      "study_heading",
                      {"seeds": 1, "params": {"families": ("circle", "trefoil"), "epochs": 3, "patience": 0,
                                              "per_family": 2, "horizons": (0.1, 0.5)}},
                      {"seeds": 1, "params": {"epochs": 300, "patience": 30, "horizons": (0.1, 0.5, 1.0)}}),
    # full: docs/models.md's budget (100 epochs, patience 30), all 68 segments, 3 seeds
    "study_output_form": ("beyond the paper", "Output form: residual, direct, continuous-time (NanoBench)",
                          "study_output_form",
                          {"seeds": 1, "params": {"epochs": 3, "patience": 0, "per_family": 2}},
                          {"params": {"epochs": 100, "patience": 30}}),
}
# Sections that are not an `almpc experiment`: name -> (run "module:function", command "module:function").
# run(cfg, engine, log) -> rows of one seed; command(cfg) -> the command line(s) behind the section.
CUSTOM = {
    "table_iv": ("almpc.reproduce.table_iv:run_table_iv", None),
    "wind_line": ("almpc.reproduce.fig7:run_wind_line", "almpc.reproduce.fig7:command"),
    "table_iv_real": ("almpc.reproduce.real_flights:run_real", "almpc.reproduce.real_flights:command"),
    "table_vi": ("almpc.reproduce.table_vi:run_table_vi", "almpc.reproduce.table_vi:command"),
    "soak": ("almpc.reproduce.own:run_soak_section", "almpc.reproduce.own:soak_command"),
    "study": ("almpc.reproduce.own:run_study_section", "almpc.reproduce.own:study_command"),
    "study_heading": ("almpc.reproduce.own:run_heading_section", "almpc.reproduce.own:heading_command"),
    "study_output_form": ("almpc.reproduce.own:run_output_form_section",
                          "almpc.reproduce.own:output_form_command"),
}
DETERMINISTIC = ("table_iv_real",)  # no seed enters: one run, whatever --seeds says
SECTION_NAMES = tuple(SECTIONS)


@dataclasses.dataclass
class SectionResult:
    """What one section produced: aggregated rows, per-seed rows, the flights' cache files
    (``flights[seed]`` = list of ``{"label", "controller", "path", ...}`` in the experiment's call
    order) and the failures (one entry per seed whose experiment stopped on a failed task)."""

    name: str
    config: dict
    rows: list
    per_seed: list
    flights: list
    failures: list
    wall_s: float
    command: str
    cpu_s: float = 0.0  # CPU seconds of the section's tasks on their workers (cached ones: when they ran)


def section_config(name: str, out: Path, quick: bool, seed: int = 0, model_path: str | None = None,
                   seeds: int | None = None, settings: dict | None = None) -> paper.ExperimentConfig:
    """The ExperimentConfig of section ``name`` (its flights kept under ``out/sections/name``)."""
    if name not in SECTIONS:
        raise ValueError(f"--only: expected names from {SECTION_NAMES}, got {name!r}")
    mode = SECTIONS[name][3] if quick else SECTIONS[name][4]
    given = dict(settings or {})
    params = {**mode.get("params", {}), **given.pop("params", {})}
    settings = {**mode, **given, "params": params}
    if seeds is not None:
        settings["seeds"] = seeds
    if name in DETERMINISTIC:
        settings["seeds"] = 1
    return paper.ExperimentConfig(out=str(Path(out) / "sections" / name), seed=seed, model_path=model_path,
                                  **settings)


def experiment_command(name: str, cfg: paper.ExperimentConfig) -> str:
    """The ``almpc experiment`` command that computes the same per-seed rows."""
    if name in CUSTOM and CUSTOM[name][1]:
        return _resolve(CUSTOM[name][1])(cfg)
    if name == "table_iv":
        from almpc.reproduce.table_iv import HORIZONS

        data = f"{cfg.out}/sim_test_s{cfg.seed + 1}.parquet"
        return (f"python -m almpc.experiments.sim_test_flights --out {data} --seed {cfg.seed + 1} "
                f"--duration {cfg.duration or 20.0:g} && almpc evaluate-prediction --vehicle paper250 "
                f"--data {data} --horizons {HORIZONS} (per seed)")
    parts = ["almpc experiment", SECTIONS[name][2], "--out", cfg.out, "--seeds", str(cfg.seeds)]
    if cfg.seed:
        parts += ["--seed", str(cfg.seed)]
    if cfg.duration is not None:
        parts += ["--duration", f"{cfg.duration:g}"]
    if cfg.loops is not None:
        parts += ["--loops", str(cfg.loops)]
    if cfg.model_path:
        parts += ["--model", cfg.model_path]
    if cfg.controllers:
        parts += ["--controllers", ",".join(cfg.controllers)]
    flags = (("faults", "--faults"), ("references", "--references"), ("minutes", "--minutes"),
             ("batch_sizes", "--batch-sizes"), ("learning_rates", "--lrs"))
    for key, flag in flags:
        if key in cfg.params:
            value = cfg.params[key]
            parts += [flag, ",".join(f"{v:g}" if isinstance(v, float | int) else str(v) for v in value)
                      if isinstance(value, list | tuple) else f"{value:g}"]
    if name == "hyperparams" and "loops" in cfg.params:
        parts += ["--loops", ",".join(str(k) for k in cfg.params["loops"])]
    return " ".join(parts)


def _resolve(name: str):
    import importlib

    module, attr = name.split(":")
    return getattr(importlib.import_module(module), attr)


# --- the hook: paper._fly calls paper.fly(setup, model=model); during a run that goes to the engine ----
_local = threading.local()
_hook_lock = threading.Lock()


def _engine_fly(setup, model=None, **_):
    """Stands in for :func:`almpc.flight.fly` inside paper's ``_fly``: the experiment's already loaded
    ``model`` is not sent; the task loads the same file (its bytes are in the task's hash)."""
    engine, log = _local.engine, _local.log
    path = engine.result_path(_flight_task(setup))
    log.append({"label": setup.label, "controller": setup.controller, "scenario": setup.scenario,
                "reference": setup.reference, "options": dict(setup.options), "path": str(path)})
    from almpc.flight import read_npz

    return read_npz(path)


def _flight_task(setup):
    from almpc.reproduce.engine import flight_task

    return flight_task(setup)


@contextlib.contextmanager
def engine_flights():
    """While active, :mod:`almpc.experiments.paper` flies through the engine of the calling thread
    (threads without one fly as before)."""
    original = paper.fly

    def dispatch(setup, model=None, **kwargs):
        if getattr(_local, "engine", None) is None:
            return original(setup, model=model, **kwargs)
        return _engine_fly(setup, model, **kwargs)

    with _hook_lock:
        paper.fly = dispatch
    try:
        yield
    finally:
        with _hook_lock:
            paper.fly = original


def _run_seed(engine, name: str, cfg: paper.ExperimentConfig) -> tuple[list, list]:
    """One seed of one section in this thread -> (rows, flights); raises TaskFailed."""
    _local.engine, _local.log = engine, []
    engine.section = name  # the tasks' CPU time is counted for this section
    try:
        if name in CUSTOM:
            return _resolve(CUSTOM[name][0])(cfg, engine, _local.log), _local.log
        params = {k: v for k, v in cfg.params.items() if k != "workers"}  # flights go to the engine
        rows = paper.EXPERIMENTS[SECTIONS[name][2]](cfg, **params)
        return rows, _local.log
    finally:
        _local.engine = None


def run_sections(engine, configs: dict[str, paper.ExperimentConfig],
                 parallel: bool) -> dict[str, SectionResult]:
    """Every seed of every section; ``parallel``: one driver thread per (section, seed), else one
    after the other in this thread (the serial executor then flies in call order)."""
    jobs = [(name, i, dataclasses.replace(cfg, seed=cfg.seed + i))
            for name, cfg in configs.items() for i in range(cfg.seeds)]
    outcome: dict[tuple, tuple] = {}
    started = {name: time.perf_counter() for name in configs}
    ended: dict[str, float] = {}

    def job(name, i, cfg):
        try:
            outcome[(name, i)] = ("ok", *_run_seed(engine, name, cfg))
        except Exception as err:  # noqa: BLE001 - reported in the section; the others go on
            outcome[(name, i)] = ("failed", f"seed {cfg.seed}: {err}", list(getattr(_local, "log", [])))
        ended[name] = time.perf_counter()

    with engine_flights():
        if parallel and len(jobs) > 1:
            pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(jobs))
            try:
                for f in [pool.submit(job, *j) for j in jobs]:
                    f.result()
            except KeyboardInterrupt:  # the driver threads give up within a second; the cache stays
                engine.stop()
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        else:
            for j in jobs:
                job(*j)
    results = {}
    for name, cfg in configs.items():
        per_seed, flights, failures = [], [], []
        for i in range(cfg.seeds):
            status, first, log = outcome[(name, i)]
            if status == "ok":
                per_seed.append(first)
                flights.append(log)
            else:
                failures.append(first)
        rows = paper.aggregate_seeds(per_seed) if per_seed else []
        results[name] = SectionResult(name, dataclasses.asdict(cfg), rows, per_seed, flights, failures,
                                      ended.get(name, started[name]) - started[name],
                                      experiment_command(name, cfg), engine.cpu_s.get(name, 0.0))
    return results


def write_section(result: SectionResult, out: Path) -> Path:
    """``out/sections/<name>/<experiment>.md`` and ``.json`` in ``almpc experiment``'s form."""
    from almpc.flight.record import dumps_strict

    exp = SECTIONS[result.name][2]  # table_iv: no SUMMARIES entry, same files
    folder = Path(out) / "sections" / result.name
    folder.mkdir(parents=True, exist_ok=True)
    md = folder / f"{exp}.md"
    table = paper.markdown_mean_std(result.rows) if result.rows else "(no completed seed)\n"
    extra = paper.SUMMARIES[exp](result.rows) if exp in paper.SUMMARIES and result.rows else ""
    md.write_text(f"# {exp}\n\ncommand: `{result.command}`\n\n{paper.AGGREGATION_NOTE}\n\n{table}\n{extra}")
    (folder / f"{exp}.json").write_text(dumps_strict(dataclasses.asdict(result), indent=1))
    return md
