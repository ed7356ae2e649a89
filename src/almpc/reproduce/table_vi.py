"""Table VI: computation time per network architecture (model prediction, model update, MPC), with
``almpc bench control``'s machinery (:func:`almpc.benchmarks.control.bench_architecture`: the
shipped trained model where its sizes match, else a network of those sizes equal to the linearised
nominal model; one Ray task per architecture, one core, one BLAS thread).

Columns: ``model_prediction_ms`` (one network step), ``model_update_ms`` (one compiled SGD update of
the last layer), ``mpc_ms`` (the MPC solve inside the Adaptive control step), ``control_step_ms``
(the whole Adaptive step: update + UT + weights + MPC), ``control_rate_hz`` (1000 /
control_step_ms); medians over the calls. The paper times an Intel i7-9750H laptop and a Jetson
Xavier NX, so the comparable claims are the trends over architectures and the ~100 Hz real-time
rate, not the absolute numbers; our numbers are from whatever machine runs the task (shared with
the report's other tasks when they run at the same time: the medians, not the tails, are shown).

The paper-form Table VI benchmark is called by name, :data:`PAPER_FORM`
(``run_table_vi(architectures=[[64, 64, 32], ...], calls=N, warmup=N, seed=S)`` -> a list of flat
JSON rows, or ``{"rows": [...]}``): :func:`almpc.benchmarks.table_vi.run_table_vi`, networks of the
architectures trained on a short seeded simulator collection (its quick recipe, cached), the shipped
64-32-32 beside them, fed a recorded transposed-parabola replay (bounds active): RTI median/p99 and
its split, IPM iterations, share of active-bound QPs, the control-step split; acados "skipped" (the
report has no acados Python). When a build has no such function the section says "not available"
and shows the control-step timing alone.
"""

from __future__ import annotations

import importlib
import math

PAPER_FORM = "almpc.benchmarks.table_vi:run_table_vi"
ARCHITECTURES = ((64, 64, 32), (128, 64, 32), (128, 128, 64), (256, 128, 128, 64))
# Table VI, Intel Core i7-9750H: architecture -> (model prediction, model update, "MPC prediction"),
# as printed (labelled ms; the MPC column falls as the network grows, so it reads as a rate)
TABLE_VI_I7 = {
    (64, 64, 32): (0.004, 0.001, 284),
    (128, 64, 32): (0.007, 0.001, 257),
    (128, 128, 64): (0.011, 0.001, 185),
    (256, 128, 128, 64): (0.017, 0.001, 75),
}
TABLE_VI_JETSON = {
    (64, 64, 32): (0.079, 0.005, 167),
    (128, 64, 32): (0.088, 0.005, 103),
    (128, 128, 64): (0.097, 0.009, 59),
    (256, 128, 128, 64): (0.121, 0.009, 11),
}
REAL_TIME_HZ = 100.0


def arch_name(hidden) -> str:
    return "-".join(str(int(w)) for w in hidden)


def time_architecture(hidden: list[int], calls: int, warmup: int, seed: int) -> dict:
    """(on a worker, one core) :func:`bench_architecture` of ``hidden`` -> its JSON result."""
    import numpy as np

    from almpc.benchmarks.control import bench_architecture
    from almpc.systems.vehicles import PAPER_QUADROTOR
    from almpc.trajectories import get_reference

    rng = np.random.default_rng([seed, *hidden])
    ref = get_reference("circle", vehicle=PAPER_QUADROTOR)
    return bench_architecture(tuple(hidden), PAPER_QUADROTOR, ref, calls, warmup, rng)


def paper_form(architectures: list, calls: int, warmup: int, seed: int) -> dict:
    """(on a worker) :data:`PAPER_FORM`'s rows, or ``{"available": False, "reason": ...}``."""
    module, name = PAPER_FORM.split(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        return {"available": False, "reason": f"{PAPER_FORM} is not in this build ({type(err).__name__})"}
    value = fn(architectures=architectures, calls=calls, warmup=warmup, seed=seed)
    rows = value.get("rows") if isinstance(value, dict) else value
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        return {"available": False, "reason": f"{PAPER_FORM} returned {type(value).__name__}, not rows"}
    return {"available": True, "rows": rows}


def run_table_vi(cfg, engine, log: list) -> list[dict]:
    """One task per architecture (``cfg.params``: ``architectures``, ``calls``, ``warmup``) and the
    paper-form call -> one row per architecture; the paper-form result is kept in the log."""
    p = cfg.params
    archs = [tuple(a) for a in p.get("architectures", ARCHITECTURES)]
    calls, warmup = int(p.get("calls", 300)), int(p.get("warmup", 30))

    def one(hidden):
        return engine.call(
            "almpc.reproduce.table_vi:time_architecture",
            {"hidden": list(hidden), "calls": calls, "warmup": warmup, "seed": cfg.seed},
            label=f"table VI {arch_name(hidden)}",
        )

    timed = engine.map_threads(one, archs)  # the architectures' tasks at once
    form = engine.call(
        "almpc.reproduce.table_vi:paper_form",
        {"architectures": [list(a) for a in archs], "calls": calls, "warmup": warmup, "seed": cfg.seed},
        label="table VI (paper form)",
    )
    log.append(
        {
            "label": "table_vi",
            "controller": "",
            "scenario": "",
            "reference": "",
            "options": {},
            "result": {"paper_form": form},
        }
    )
    rows = []
    for hidden, t in zip(archs, timed, strict=True):
        step = t["adaptive_step_wall"]["median_ms"]
        rows.append(
            {
                "variant": arch_name(hidden),
                "status": "completed",
                "crashed": False,
                "crash_reason": "",
                "model": t["model"],
                "model_prediction_ms": t["model_prediction"]["median_ms"],
                "model_update_ms": t["model_update_sgd_compiled"]["median_ms"],
                "mpc_ms": t["adaptive_mpc"]["median_ms"],
                "control_step_ms": step,
                "control_rate_hz": 1000.0 / step if step > 0 else math.nan,
                "learner_finite": t["learners_finite"],
            }
        )
    return rows


def command(cfg) -> str:
    p = cfg.params
    archs = ",".join(arch_name(a) for a in p.get("architectures", ARCHITECTURES))
    calls, warmup = p.get("calls", 300), p.get("warmup", 30)
    return (
        f"almpc bench control --architectures {archs} --calls {calls} --warmup {warmup} --seed {cfg.seed}; "
        f"python benchmarks/table_vi.py --recipe quick --architectures {archs} --calls {calls} "
        f"--warmup {warmup} --seed {cfg.seed} (the paper form)"
    )
