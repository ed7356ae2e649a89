"""``almpc experiment faults``: the six controllers x every fault of :mod:`almpc.flight.faults`, on
hover and on the circle (default scenario), one fault at ``t = 5 s`` in a 12 s flight.

Per flight (one row): crashed; recovered and when (:func:`recovery`); the largest position error
after the fault; every counter of the record (``count_<key>``, summed over seeds); learner finite at
the end. :func:`faults_table` groups the aggregated rows by reference and fault, and
:func:`fault_goals` states the issue's goals (no crash, finite learner, Adaptive back on track no
later than Static) as met or not, cell by cell.
"""

from __future__ import annotations

import math

import numpy as np

from almpc.control.controllers import PAPER_CONTROLLERS
from almpc.flight.faults import FAULT_NAMES, Fault
from almpc.flight.record import failure_counts
from almpc.io import number_or_nan

FAULT_REFERENCES = ("hover", "circle")
FAULT_TIME_S = 5.0
FAULT_DURATION_S = 12.0
RECOVERY_FACTOR = 2.0   # back on track: error RMS under twice the pre-fault RMSE
RECOVERY_WINDOW_S = 0.5  # the error's trailing RMS window (one noisy step is not a departure)
PRE_FAULT_WINDOW_S = 3.0  # the pre-fault RMSE is over [t_fault - 3 s, t_fault)
ONLINE = ("static_ol", "adaptive")  # learner faults need online learning
SGD_ONLY = ("lr_shock",)  # multiplies the SGD learner's learning rate: the other learners have none


def recovery(t: np.ndarray, error: np.ndarray, fault_t: float, *, completed: bool = True,
             factor: float = RECOVERY_FACTOR, window: float = RECOVERY_WINDOW_S,
             pre_window: float = PRE_FAULT_WINDOW_S) -> dict:
    """Whether and when a flight got back on track after a fault at ``fault_t`` [s].

    Args:
        t: ``(T,)`` [s] step times (uniform). error: ``(T,)`` [m] position error |p - p_des|.
        completed: False for a crashed flight (never recovered).
    Returns:
        ``pre_fault_rmse_m`` (over ``[fault_t - pre_window, fault_t)``), ``threshold_m``
        (``factor`` x it), ``max_deviation_m`` (largest error at ``t >= fault_t``), ``recovered``
        (the trailing ``window`` RMS of the error is under the threshold from some time on, to the
        end of a completed flight), ``recovery_s`` (that time - ``fault_t``; 0 if it never left;
        NaN if not recovered).
    """
    t, error = np.asarray(t, float), np.asarray(error, float)
    pre = error[(t >= fault_t - pre_window) & (t < fault_t)]
    pre_rmse = float(np.sqrt(np.mean(pre**2))) if pre.size else math.nan
    after = t >= fault_t
    out = {"pre_fault_rmse_m": pre_rmse, "threshold_m": factor * pre_rmse,
           "max_deviation_m": float(np.max(error[after])) if after.any() else math.nan,
           "recovered": False, "recovery_s": math.nan}
    if not completed or not after.any() or not math.isfinite(pre_rmse):
        return out
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    n = max(1, int(round(window / dt)))
    sq = np.concatenate(([0.0], np.cumsum(np.where(np.isfinite(error), error, np.inf) ** 2)))
    idx = np.arange(len(t))
    lo = np.maximum(idx + 1 - n, 0)
    rms = np.sqrt((sq[idx + 1] - sq[lo]) / (idx + 1 - lo))  # trailing RMS ending at each step
    above = np.flatnonzero(after & ~(rms <= out["threshold_m"]))
    if above.size and above[-1] == len(t) - 1:
        return out  # still off track at the end
    first = np.flatnonzero(after)[0]
    back = above[-1] + 1 if above.size else first
    out["recovered"], out["recovery_s"] = True, float(max(t[back] - fault_t, 0.0))
    return out


def fault_cells(faults=FAULT_NAMES, references=FAULT_REFERENCES, controllers=PAPER_CONTROLLERS):
    """``(fault, reference, controller)`` for every applicable combination (learner faults only for
    the controllers that learn online)."""
    for text in faults:
        name = Fault.parse(text).name  # checks the name and parameters
        for reference in references:
            for c in controllers:
                if name in ("learner_shock", "lr_shock") and c not in ONLINE:
                    continue
                yield text, reference, c


def _fault_time(text: str) -> float:
    return float(Fault.parse(text).params["t"])


def faults_for(learner: str, faults=None) -> tuple[str, ...]:
    """The faults flown with ``learner``: ``faults`` (names or ``name:key=value``), by default every
    fault the learner can take (:data:`SGD_ONLY` needs the SGD learner's learning rate). Raises
    ValueError, before any flight, for an SGD-only fault named with another learner."""
    if faults is None:
        return tuple(f for f in FAULT_NAMES if learner == "sgd" or f not in SGD_ONLY)
    faults = tuple(faults)
    wrong = [f for f in faults if Fault.parse(f).name in SGD_ONLY and learner != "sgd"]
    if wrong:
        raise ValueError(f"--faults: {', '.join(wrong)} multiplies the SGD learner's learning rate; the "
                         f"{learner} learner has none (leave it out, or --learner sgd)")
    return faults


def run_faults(cfg, faults=None, references=FAULT_REFERENCES, workers: int = 1,
               guard: bool = True) -> list[dict]:
    """The six controllers x ``faults`` (names or ``name:key=value``; default :func:`faults_for` the
    learner) x ``references``, one flight each (``cfg.duration`` or 12 s; the fault at its own ``t``,
    5 s by default). ``guard=False`` flies the paper's raw loop (no estimate guard, no learner/solver
    guard rails)."""
    from almpc.experiments import paper
    from almpc.experiments.pool import map_cells

    bad = [r for r in references if r not in ("hover", "circle")]
    if bad:
        raise ValueError(f"references: expected hover and/or circle, got {bad}")
    faults = faults_for(cfg.flown_learner, faults)
    controllers = paper._controllers(cfg, PAPER_CONTROLLERS)
    combos = list(fault_cells(faults, references, controllers))
    duration = cfg.duration or FAULT_DURATION_S
    extra = {} if guard else {"guard_estimates": False, "options": {"guard_rails": False}}
    cells = [(cfg, dict(controller=c, scenario=f"default+{f}", reference=r, duration=duration,
                        log_subdir="faults" if guard else "faults_no_guard", **extra))
             for f, r, c in combos]
    records = map_cells(cells, workers)
    return [fault_row(rec, f, _fault_time(f)) for (f, _, _), rec in zip(combos, records, strict=True)]


def fault_row(record, fault: str, fault_t: float) -> dict:
    """One flight's row: the paper row's columns, :func:`recovery` and every raw counter."""
    from almpc.experiments.paper import _row

    rec = recovery(record.t, record.position_error, fault_t, completed=record.completed)
    counters = {f"count_{k}": int(v) for k, v in sorted(record.counters.items())}
    rec["recovered"] = float(rec["recovered"])  # averaged over the completed seeds: the fraction
    return _row(record, variant=fault, **rec, **counters)


def _ratio(row: dict, key: str) -> str:
    return f"{round(row[key] * row['completed'])}/{row['seeds']}" if row["completed"] else f"0/{row['seeds']}"


def _failures(row: dict) -> str:
    counters = {k[6:]: v for k, v in row.items() if k.startswith("count_") and not k.endswith("_std")}
    return ", ".join(f"{k} {v}" for k, v in failure_counts(counters).items()) or "none"


def faults_table(rows: list[dict]) -> str:
    """Aggregated rows (``paper.aggregate_seeds``) as one markdown line per (reference, fault,
    controller): crashed, recovered (and the mean recovery time over the recovered seeds), the
    largest deviation after the fault, learner non-finite at the end, the non-zero failure counters
    (summed over seeds)."""
    from almpc.experiments.paper import _fmt

    lines = ["| reference | fault | controller | crashed | recovered | recovery [s] | max deviation [m] "
             "| learner non-finite | failure counters (sum over seeds) |", "|" + "---|" * 9]
    for r in rows:
        lines.append(f"| {r['reference']} | {r['variant']} | {r['controller']} | "
                     f"{r['crashed']}/{r['seeds']} | "
                     f"{_ratio(r, 'recovered')} | {_fmt(r['recovery_s'])} | {_fmt(r['max_deviation_m'])} | "
                     f"{r['learner_nonfinite']} | {_failures(r)} |")
    return "\n".join(lines) + "\n\n" + fault_goals(rows)


def fault_goals(rows: list[dict]) -> str:
    """The goals, measured: cells with a crash or a non-finite learner; (reference, fault) pairs
    where Adaptive was back on track later than Static (mean recovery time) or recovered less."""
    crashed = [f"{r['reference']}/{r['variant']}/{r['controller']} ({r['crashed']}/{r['seeds']})"
               for r in rows if r["crashed"]]
    nonfinite = [f"{r['reference']}/{r['variant']}/{r['controller']}" for r in rows if r["learner_nonfinite"]]
    cells = {(r["reference"], r["variant"], r["controller"]): r for r in rows}
    later, compared = [], 0
    for (ref, fault, c), a in cells.items():
        s = cells.get((ref, fault, "static"))
        if c != "adaptive" or s is None:
            continue
        compared += 1
        a_rec, s_rec = _recovered_seeds(a), _recovered_seeds(s)
        a_t, s_t = number_or_nan(a["recovery_s"]), number_or_nan(s["recovery_s"])
        slower = math.isfinite(a_t) and math.isfinite(s_t) and a_t > s_t + 1e-9
        if a_rec < s_rec or slower:
            later.append(f"{ref}/{fault} (Adaptive {_rec(a)}, Static {_rec(s)})")
    return ("**Goals.** No crash: " + ("met" if not crashed else f"**not met** in {len(crashed)} cells: "
                                       + "; ".join(crashed)) + ".\n"
            "Learner finite at the end: " + ("met" if not nonfinite else f"**not met** in {len(nonfinite)} "
                                              "cells: " + "; ".join(nonfinite)) + ".\n"
            f"Adaptive back on track no later than Static ({compared} fault/reference pairs): "
            + ("not measured (no fault flown by both)" if not compared else
               "met" if not later else f"**not met** in {len(later)}: " + "; ".join(later)) + ".\n")


def _recovered_seeds(r: dict) -> float:
    """Seeds that recovered: the completed seeds' recovered fraction x their count (0 when none
    completed, whose fraction is NaN or null)."""
    fraction = number_or_nan(r["recovered"])
    return fraction * r["completed"] if r["completed"] and math.isfinite(fraction) else 0.0


def _rec(r: dict) -> str:
    from almpc.experiments.paper import _fmt

    return f"recovered {_ratio(r, 'recovered')}, {_fmt(r['recovery_s'])} s"
