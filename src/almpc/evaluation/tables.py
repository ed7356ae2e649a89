"""Evaluate several predictors on several flights at several horizons; the tables and JSON of the results.

``evaluate(predictors, flights, horizons)`` runs :mod:`almpc.evaluation.rollout` for every
(predictor, flight, horizon) and keeps the window errors, so results can be summarised per
flight, per group of flights (trajectory / family) and pooled over everything.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np

from almpc.data.flightlog import FlightLog

from .prediction import bind_step
from .rollout import DIVERGED_V, DIVERGED_W, Summary, errors_at_horizons, horizon_steps, summarize

DEFAULT_HORIZONS = (0.01, 0.1, 0.5, 1.0)
DEFAULT_STRIDE_S = 0.1
GROUP_KEYS = ("reference", "trajectory_type", "family", "trajectory_id")

POOLED_DEFINITION = (
    "v_rmse / w_rmse: pooled component RMSE = sqrt(mean squared error over every compared sample of every "
    "finite window of every flight, averaged over the 3 components; = RMS error norm / sqrt 3); "
    "*_rmse_mean / *_rmse_std: mean and population std of the per-window RMSEs; windows start every "
    "`stride_s` seconds and roll `horizon` seconds open loop with the logged inputs; compared samples are "
    f"steps 1..H. diverged: windows whose prediction is non-finite or has |v| > {DIVERGED_V:g} m/s or "
    f"|w| > {DIVERGED_W:g} rad/s at some step, counted and left out of every statistic; "
    "windows_total = windows + diverged."
)


def horizon_key(h: float) -> str:
    """JSON key of a horizon: ``str(float(h))`` -> ``"0.01"``, ``"0.1"``, ``"1.0"``."""
    return str(float(h))


def flight_group(flight: FlightLog) -> str:
    """The trajectory of a flight: ``reference`` / ``trajectory_type`` / ``family`` meta, else its name."""
    for key in GROUP_KEYS:
        value = flight.meta.get(key)
        if value:
            return str(value)
    return flight.name or "flight"


@dataclasses.dataclass(frozen=True, eq=False)
class Evaluation:
    """Window errors ``errors[model][flight_index][horizon_key]`` with the flights and horizons."""

    flights: tuple
    horizons: tuple
    stride_s: float
    step_s: float  # the evaluation step: comparisons with the log every step_s seconds
    errors: dict
    skipped: dict  # model -> reason it could not be evaluated on some flights

    @property
    def model_names(self) -> list[str]:
        return list(self.errors)

    def summary(self, model: str, horizon: float, flight_indices=None) -> Summary:
        idx = range(len(self.flights)) if flight_indices is None else flight_indices
        key = horizon_key(horizon)
        return summarize([self.errors[model][i][key] for i in idx if i in self.errors[model]])

    def groups(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for i, f in enumerate(self.flights):
            out.setdefault(flight_group(f), []).append(i)
        return out

    def diverged_windows(self) -> dict:
        """Every window that diverged, by name: ``{model: {horizon_key: [{"flight", "group",
        "start_row", "start_s"}]}}`` (``start_s`` from the flight's first sample), only models and
        horizons that have one."""
        out: dict = {}
        for m in self.model_names:
            for h in self.horizons:
                key = horizon_key(h)
                rows = [window_record(self.flights[i], k) for i, e in sorted(self.errors[m].items())
                        for k in e[key].diverged_starts]
                if rows:
                    out.setdefault(m, {})[key] = rows
        return out

    # --- reports ---------------------------------------------------------------------------
    def pooled(self) -> dict:
        """``{model: {horizon_key: Summary dict}}`` over all flights."""
        return {m: {horizon_key(h): _clean(self.summary(m, h).as_dict()) for h in self.horizons}
                for m in self.model_names}

    def per_flight(self) -> list[dict]:
        rows = []
        for i, f in enumerate(self.flights):
            models = {m: {horizon_key(h): _clean(self.summary(m, h, [i]).as_dict()) for h in self.horizons}
                      for m in self.model_names if i in self.errors[m]}
            rows.append({"name": f.name, "group": flight_group(f), "samples": int(f.t.size),
                         "duration_s": round(f.duration, 3), "models": models})
        return rows

    def per_group(self) -> dict:
        return {g: {m: {horizon_key(h): _clean(self.summary(m, h, idx).as_dict()) for h in self.horizons}
                    for m in self.model_names}
                for g, idx in self.groups().items()}


def window_record(flight: FlightLog, start_row: int, **extra) -> dict:
    """One window named so a reader can find it in the log: flight, group, start row and time [s]."""
    return {"flight": flight.name, "group": flight_group(flight), "start_row": int(start_row),
            "start_s": round(float(flight.t[start_row] - flight.t[0]), 6), **extra}


def evaluation_step(predictors: dict, flights: list[FlightLog]) -> float:
    """The comparison step [s]: the largest learned model step, else the flights' median step.

    Rounded to 1e-6 s so 0.00999999 s (a median of jittery time stamps) reads as 0.01 s.
    """
    steps = [float(p.dt) for p in predictors.values() if p.dt is not None]
    steps.append(float(np.median([f.dt for f in flights])) if flights else 0.0)
    return round(max(steps), 6)


def evaluate(predictors: dict, flights: list[FlightLog], horizons=DEFAULT_HORIZONS, *,
             stride_s: float = DEFAULT_STRIDE_S, step_s: float | None = None,
             progress: bool = False) -> Evaluation:
    """Evaluate ``predictors`` (name -> :class:`~almpc.evaluation.prediction.Predictor`) on ``flights``.

    All models are compared with the log at the same instants, every ``step_s`` seconds (default
    :func:`evaluation_step`); every horizon must be a whole number of such steps. A predictor
    that cannot run on a flight (wrong input kind, a step that does not divide ``step_s``) is
    skipped for that flight with its reason in ``Evaluation.skipped``; nothing is dropped silently.
    """
    horizons = tuple(float(h) for h in horizons)
    if not horizons or any(not h > 0 for h in horizons):
        raise ValueError(f"horizons: expected positive values [s], got {horizons}")
    if not stride_s > 0:
        raise ValueError(f"stride_s: expected > 0 s, got {stride_s}")
    if not flights:
        raise ValueError("flights: expected at least one flight to evaluate")
    step_s = evaluation_step(predictors, flights) if step_s is None else float(step_s)
    comparisons = {h: horizon_steps(h, step_s) for h in horizons}  # raises for off-grid horizons
    errors: dict = {name: {} for name in predictors}
    skipped: dict = {}
    for i, flight in enumerate(flights):
        if progress:
            print(f"[{i + 1}/{len(flights)}] {flight.name}", file=sys.stderr)
        stride = max(1, int(round(stride_s / flight.dt)))
        for name, (bound, u, compare_every, step_every) in bind_all(predictors, flight, step_s, skipped):
            per_h = errors_at_horizons(bound, flight.t, flight.x, u, flight.dt, list(comparisons.values()),
                                       stride, compare_every=compare_every, step_every=step_every)
            errors[name][i] = {horizon_key(h): e for h, e in zip(comparisons, per_h, strict=True)}
    return Evaluation(tuple(flights), horizons, float(stride_s), step_s, errors, skipped)


def bind_all(predictors: dict, flight: FlightLog, step_s: float, skipped: dict):
    """Yield ``(name, (bound predictor, inputs (T, 4), compare_every, step_every))`` for every predictor
    that can run on ``flight`` at the evaluation step ``step_s``; the others get their reason appended
    to ``skipped[name]`` (``"<flight>: <reason>"``)."""
    for name, predictor in predictors.items():
        try:
            compare_every = horizon_steps(step_s, flight.dt)
            bound, step_every = bind_step(predictor, flight.dt)
            if compare_every % step_every:
                raise ValueError(f"model step {bound.dt} s does not divide the evaluation step {step_s} s")
            u = np.asarray(bound.inputs(flight), float)
        except ValueError as err:
            skipped.setdefault(name, []).append(f"{flight.name}: {err}")
            continue
        yield name, (bound, u, compare_every, step_every)


def _clean(d: dict) -> dict:
    """JSON-safe: NaN -> None, floats rounded to 6 significant digits."""
    out = {}
    for k, v in d.items():
        if isinstance(v, float):
            out[k] = None if not math.isfinite(v) else float(f"{v:.6g}")
        else:
            out[k] = v
    return out


# --- text tables --------------------------------------------------------------------------------
DIVERGED_NOTE = (f"diverged: the prediction became non-finite or passed |v| > {DIVERGED_V:g} m/s or "
                 f"|w| > {DIVERGED_W:g} rad/s; statistics cover the finite windows only")


def format_table(evaluation: Evaluation, *, by_group: bool = True) -> str:
    """Table IV layout: one row per trajectory (or flight) and horizon; ``v`` then ``w`` columns,
    each ``mean +- std`` over windows, one column per model; a last block with pooled RMSE.
    A cell whose model diverged on some windows reads ``diverged in k of n windows`` (:func:`cell`)."""
    models = evaluation.model_names
    if by_group:
        rows = [(g, idx) for g, idx in evaluation.groups().items()]
    else:
        rows = [(f.name, [i]) for i, f in enumerate(evaluation.flights)]
    head = ["trajectory" if by_group else "flight", "H [s]"]
    head += [f"v {m}" for m in models] + [f"w {m}" for m in models]
    lines = [head]
    for label, idx in rows:
        for h in evaluation.horizons:
            s = [evaluation.summary(m, h, idx) for m in models]
            lines.append([label, horizon_key(h)] + [cell(x, "v") for x in s] + [cell(x, "w") for x in s])
    for h in evaluation.horizons:
        s = [evaluation.summary(m, h) for m in models]
        lines.append(["pooled RMSE", horizon_key(h)] + [cell(x, "v", pooled=True) for x in s]
                     + [cell(x, "w", pooled=True) for x in s])
    widths = [max(len(r[c]) for r in lines) for c in range(len(head))]
    text = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)) for r in lines]
    text.insert(1, "  ".join("-" * w for w in widths))
    if any(evaluation.summary(m, h).diverged for m in models for h in evaluation.horizons):
        text.append(DIVERGED_NOTE)
    return "\n".join(text)


def format_markdown(evaluation: Evaluation, horizon: float, models=None) -> str:
    """Markdown Table IV at one horizon: rows = trajectories, ``v`` and ``w`` mean +- std per model."""
    models = list(models or evaluation.model_names)
    head = "| trajectory | " + " | ".join(f"v {m}" for m in models) + " | " + \
        " | ".join(f"w {m}" for m in models) + " |"
    sep = "|" + "---|" * (1 + 2 * len(models))
    lines = [head, sep]
    for g, idx in evaluation.groups().items():
        s = [evaluation.summary(m, horizon, idx) for m in models]
        lines.append(f"| {g} | " + " | ".join(cell(x, "v") for x in s) + " | "
                     + " | ".join(cell(x, "w") for x in s) + " |")
    s = [evaluation.summary(m, horizon) for m in models]
    lines.append("| **pooled RMSE** | " + " | ".join(cell(x, "v", pooled=True) for x in s) + " | "
                 + " | ".join(cell(x, "w", pooled=True) for x in s) + " |")
    if any(x.diverged for x in s):
        lines += ["", DIVERGED_NOTE]
    return "\n".join(lines)


def cell(summary: Summary, quantity: str, *, pooled: bool = False) -> str:
    """A table cell of ``quantity`` ("v" | "w"): ``mean +- std`` of the window RMSEs (or, ``pooled``,
    the pooled RMSE); when windows diverged, ``diverged in k of n windows`` and, if any window stayed
    finite, the value over those, labelled: ``diverged in 3 of 40 windows; finite 37: 0.120 +- 0.010``."""
    if pooled:
        value = _num(getattr(summary, f"{quantity}_rmse"))
    else:
        value = _pm(getattr(summary, f"{quantity}_rmse_mean"), getattr(summary, f"{quantity}_rmse_std"))
    if not summary.diverged:
        return value
    text = f"diverged in {summary.diverged} of {summary.windows_total} windows"
    return text + (f"; finite {summary.windows}: {value}" if summary.windows else "")


def win_counts(evaluation: Evaluation, horizon: float, better: str = "discrete",
               than: str = "continuous") -> dict:
    """Where ``better`` has the lower window RMSE than ``than`` (v and w), on the windows where both
    are finite only (a window either model diverged on is left out of both, and counted).

    Returns ``{"v", "w"}``: trajectories (groups) on which ``better``'s mean window RMSE over those
    windows is lower; ``"groups"``: groups with at least one such window; ``"v_windows"``,
    ``"w_windows"``: windows on which ``better`` is lower; ``"windows_compared"``; and
    ``"windows_excluded"``: windows both models rolled out but at least one diverged on.
    """
    out = {"v": 0, "w": 0, "groups": 0, "v_windows": 0, "w_windows": 0, "windows_compared": 0,
           "windows_excluded": 0}
    if better not in evaluation.errors or than not in evaluation.errors:
        return out
    key = horizon_key(horizon)
    for idx in evaluation.groups().values():
        rmse = {"v": ([], []), "w": ([], [])}
        for i in idx:
            if i not in evaluation.errors[better] or i not in evaluation.errors[than]:
                continue
            a, b = evaluation.errors[better][i][key], evaluation.errors[than][i][key]
            both = np.intersect1d(a.starts, b.starts)
            started = np.intersect1d(np.union1d(a.starts, a.diverged_starts),
                                     np.union1d(b.starts, b.diverged_starts))
            out["windows_excluded"] += int(started.size - both.size)
            ra, rb = np.searchsorted(a.starts, both), np.searchsorted(b.starts, both)
            for q, (xa, xb) in (("v", (a.v_window_rmse, b.v_window_rmse)),
                                ("w", (a.w_window_rmse, b.w_window_rmse))):
                rmse[q][0].append(xa[ra])
                rmse[q][1].append(xb[rb])
        va, vb = (np.concatenate(r) if r else np.zeros(0) for r in rmse["v"])
        if not va.size:
            continue
        wa, wb = (np.concatenate(r) for r in rmse["w"])
        out["groups"] += 1
        out["windows_compared"] += int(va.size)
        out["v"] += int(va.mean() < vb.mean())
        out["w"] += int(wa.mean() < wb.mean())
        out["v_windows"] += int(np.sum(va < vb))
        out["w_windows"] += int(np.sum(wa < wb))
    return out


def format_wins(evaluation: Evaluation, horizon: float, better: str = "discrete",
                than: str = "continuous") -> str:
    """One line: :func:`win_counts` of ``better`` against ``than`` at ``horizon``, with the window counts."""
    c = win_counts(evaluation, horizon, better, than)
    n = c["windows_compared"]
    groups = c["groups"]
    return (f"{better} < {than} at {horizon_key(horizon)} s (mean window RMSE over the {n} windows where "
            f"both are finite; {c['windows_excluded']} left out where one diverged): on {c['v']}/{groups} "
            f"trajectories for v, {c['w']}/{groups} for w; on {c['v_windows']}/{n} windows for v, "
            f"{c['w_windows']}/{n} for w")


def _pm(mean: float, std: float) -> str:
    return "-" if not math.isfinite(mean) else f"{_num(mean)} +- {_num(std)}"


def _num(v: float) -> str:
    """3 decimals; scientific from 1e4 on (a value must never print 150 digits)."""
    if not math.isfinite(v):
        return "-"
    return f"{v:.3f}" if abs(v) < 1e4 else f"{v:.1e}"
