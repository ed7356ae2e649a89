"""The NanoBench benchmark's multi-step metric: mean error norms at every horizon h = 1..50 steps.

``almpc evaluate-prediction --metric nanobench``. For every flight (one clean segment of one file:
a window never crosses files or segments) and every row ``k`` that can start a window of ``h``
steps (samples ``k .. k + h`` finite and evenly spaced, :func:`~almpc.evaluation.rollout.window_starts`
with a stride of one row), each model rolls ``h`` evaluation steps open loop from the logged
``x_k`` with the logged inputs (the same rollout as the RMSE tables), and at step ``h`` only:

* ``p_error_norm = ||p̂_{k+h} - p_{k+h}||`` [m] (world frame);
* ``v_error_norm = ||v̂ - v||`` [m/s] (world frame);
* ``w_error_norm = ||ŵ - w||`` [rad/s] (body frame);
* ``attitude_error_rad`` = the geodesic angle between ``q̂`` and ``q``, ``2 arccos |<q̂/||q̂||, q>|``
  in ``[0, π]`` [rad];

each is then the **mean over all windows of all flights** (one window, one weight). Unlike the pooled
RMSE (:mod:`~almpc.evaluation.rollout`), this is a mean of norms (not squared, not divided by the
3 components) of the error at the horizon (not over the steps ``1..h``). A window whose prediction
diverged at some step ``1..h`` (the rollout module's definition: non-finite, or ``||v|| > 100 m/s``
or ``||w|| > 100 rad/s``) is counted in ``diverged`` and left out. Horizons count evaluation steps
(the data step, 10 ms, on NanoBench): ``h = 10`` is the key ``"0.1"``, ``h = 50`` is ``"0.5"``.
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from almpc.data.flightlog import FlightLog
from almpc.systems.state import P, Q, V, W

from .rollout import DIVERGED_V, DIVERGED_W, rollout, window_starts
from .tables import bind_all, evaluation_step, flight_group, horizon_key, window_record

NANOBENCH_STEPS = 50  # h = 1..50 steps of 10 ms: the benchmark's 0.01 .. 0.5 s
TABLE_STEPS = (1, 10, 50)  # the horizons of the text table and of the per-flight JSON
QUANTITIES = ("p_error_norm", "v_error_norm", "w_error_norm", "attitude_error_rad")

DEFINITION = (
    "NanoBench metric: for every row k of every flight that can start an h-step window (never across "
    "files or clean segments), the model rolls h evaluation steps open loop with the logged inputs; at "
    "step h: p/v/w_error_norm = Euclidean norm of the error [m, m/s, rad/s], attitude_error_rad = geodesic "
    "angle 2 arccos|<q_hat, q>| [rad]; each is the mean over all windows of all flights; h = 1..50 "
    "steps, keyed by h * step in seconds; windows that diverged at some step 1..h (non-finite, or "
    f"|v| > {DIVERGED_V:g} m/s, |w| > {DIVERGED_W:g} rad/s) are counted in `diverged` and left out."
)


@dataclasses.dataclass(frozen=True, eq=False)
class FlightErrorNorms:
    """Sums of the error norms of one model on one flight, per horizon ``h = 1..steps``.

    Attributes:
        sums: ``(steps, 4)`` sums over the finite windows of :data:`QUANTITIES` (p, v, w, attitude).
        windows: ``(steps,)`` finite windows per horizon.
        diverged: ``(steps,)`` windows that diverged at some step ``1..h``.
        diverged_starts: ``(d,)`` start rows of the windows that diverged at some step ``1..steps``.
        diverged_first_step: ``(d,)`` the first step ``h`` (1-based) at which each of them had.
    """

    sums: np.ndarray
    windows: np.ndarray
    diverged: np.ndarray
    diverged_starts: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    diverged_first_step: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))


def attitude_angle(q_pred: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """``(..., 4), (..., 4) -> (...)``: geodesic angle [rad] in ``[0, π]``; ``q_pred`` need not be unit."""
    dot = np.abs(np.sum(q_pred * q_true, axis=-1))
    dot = dot / (np.linalg.norm(q_pred, axis=-1) * np.linalg.norm(q_true, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def flight_error_norms(predictor, t: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float,
                       steps: int = NANOBENCH_STEPS, *, compare_every: int = 1,
                       step_every: int = 1, start_every: int = 1) -> FlightErrorNorms:
    """:class:`FlightErrorNorms` of a bound predictor on one flight (``t (T,)``, ``x (T, 13)``, ``u (T, 4)``).

    One rollout of ``steps`` comparisons from every row that can start a one-step window; the
    windows of horizon ``h`` are those of them whose ``h`` steps lie in the flight (module docstring).
    ``start_every > 1`` keeps every n-th of those starts (a budget knob, not the benchmark's metric).
    """
    if int(start_every) != start_every or start_every < 1:
        raise ValueError(f"start_every: expected an integer >= 1, got {start_every}")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps: expected an integer >= 1, got {steps}")
    sums, windows, diverged = np.zeros((steps, len(QUANTITIES))), np.zeros(steps, int), np.zeros(steps, int)
    starts = window_starts(t, x, u, dt, compare_every, 1)[::int(start_every)]
    if starts.size == 0:
        return FlightErrorNorms(sums, windows, diverged)
    pad = steps * compare_every  # rows past the end are never compared (masked below)
    x_pad = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
    u_pad = np.concatenate([u, np.repeat(u[-1:], pad, axis=0)])
    pred = rollout(predictor, x_pad, u_pad, starts, steps, compare_every=compare_every, step_every=step_every)
    with np.errstate(all="ignore"):
        bad = ~np.all(np.isfinite(pred[:, 1:]), axis=-1)
        bad |= np.linalg.norm(pred[:, 1:, V], axis=-1) > DIVERGED_V
        bad |= np.linalg.norm(pred[:, 1:, W], axis=-1) > DIVERGED_W
    bad = np.logical_or.accumulate(bad, axis=1)  # (n, steps): diverged at some step 1..h
    in_flight_at = np.zeros_like(bad)  # (n, steps): the window's h steps lie in the flight
    for h in range(1, steps + 1):
        in_flight = np.isin(starts, window_starts(t, x, u, dt, h * compare_every, 1))
        in_flight_at[:, h - 1] = in_flight
        ok = in_flight & ~bad[:, h - 1]
        diverged[h - 1] = int(np.sum(in_flight & bad[:, h - 1]))
        windows[h - 1] = int(ok.sum())
        if not ok.any():
            continue
        p, truth = pred[ok, h], x_pad[starts[ok] + h * compare_every]
        sums[h - 1] = [np.linalg.norm(p[:, P] - truth[:, P], axis=-1).sum(),
                       np.linalg.norm(p[:, V] - truth[:, V], axis=-1).sum(),
                       np.linalg.norm(p[:, W] - truth[:, W], axis=-1).sum(),
                       attitude_angle(p[:, Q], truth[:, Q]).sum()]
    # each diverged window once, with its first bad step (a window that would only diverge past the
    # end of the flight is not one of the flight's windows at that horizon)
    first = np.argmax(bad, axis=1)
    listed = bad[:, -1] & in_flight_at[np.arange(starts.size), first]
    return FlightErrorNorms(sums, windows, diverged, starts[listed].astype(int),
                            (first[listed] + 1).astype(int))


@dataclasses.dataclass(frozen=True, eq=False)
class ErrorNormEvaluation:
    """``norms[model][flight_index]`` (:class:`FlightErrorNorms`) with the flights and the step."""

    flights: tuple
    steps: int
    step_s: float
    norms: dict
    skipped: dict  # model -> reasons it could not run on some flights

    @property
    def model_names(self) -> list[str]:
        return list(self.norms)

    def key(self, h: int) -> str:
        """JSON key of horizon ``h`` steps: ``h * step_s`` in seconds, ``"0.1"`` for 10 x 10 ms."""
        return horizon_key(round(h * self.step_s, 9))

    def summary(self, model: str, h: int, flight_indices=None) -> dict:
        """Means of :data:`QUANTITIES` at ``h`` steps over the flights' finite windows (None if none),
        with ``windows``, ``diverged``, ``windows_total`` and ``steps``."""
        idx = range(len(self.flights)) if flight_indices is None else flight_indices
        parts = [self.norms[model][i] for i in idx if i in self.norms[model]]
        n = sum(int(f.windows[h - 1]) for f in parts)
        d = sum(int(f.diverged[h - 1]) for f in parts)
        sums = sum((f.sums[h - 1] for f in parts), np.zeros(len(QUANTITIES)))
        out = {q: (float(f"{s / n:.6g}") if n else None) for q, s in zip(QUANTITIES, sums, strict=True)}
        return out | {"windows": n, "diverged": d, "windows_total": n + d, "steps": h}

    def diverged_windows(self) -> dict:
        """Every window that diverged within ``steps``: ``{model: [{"flight", "group", "start_row",
        "start_s", "diverged_at_s"}]}`` (``diverged_at_s``: the first compared step past the envelope
        or non-finite, from the window's start), only models that have one."""
        out: dict = {}
        for m in self.model_names:
            rows = [window_record(self.flights[i], k, diverged_at_s=round(int(h) * self.step_s, 9))
                    for i, f in sorted(self.norms[m].items())
                    for k, h in zip(f.diverged_starts, f.diverged_first_step, strict=True)]
            if rows:
                out[m] = rows
        return out

    def pooled(self) -> dict:
        """``{model: {horizon_key: summary}}`` for every ``h = 1..steps``, over all flights."""
        return {m: {self.key(h): self.summary(m, h) for h in range(1, self.steps + 1)}
                for m in self.model_names}

    def groups(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for i, f in enumerate(self.flights):
            out.setdefault(flight_group(f), []).append(i)
        return out

    def per_group(self, table_steps=TABLE_STEPS) -> dict:
        """``{group: {model: {horizon_key: summary}}}`` at ``table_steps``."""
        hs = [h for h in table_steps if h <= self.steps]
        return {g: {m: {self.key(h): self.summary(m, h, idx) for h in hs} for m in self.model_names}
                for g, idx in self.groups().items()}

    def per_flight(self, table_steps=TABLE_STEPS) -> list[dict]:
        """Per flight: ``{name, group, models: {model: {horizon_key: summary}}}`` at ``table_steps``."""
        hs = [h for h in table_steps if h <= self.steps]
        return [{"name": f.name, "group": flight_group(f),
                 "models": {m: {self.key(h): self.summary(m, h, [i]) for h in hs}
                            for m in self.model_names if i in self.norms[m]}}
                for i, f in enumerate(self.flights)]


def evaluate_error_norms(predictors: dict, flights: list[FlightLog], steps: int = NANOBENCH_STEPS, *,
                         step_s: float | None = None, progress: bool = False,
                         start_every: int = 1) -> ErrorNormEvaluation:
    """The NanoBench metric of ``predictors`` (name -> Predictor) on ``flights``, ``h = 1..steps``.

    The evaluation step is :func:`~almpc.evaluation.tables.evaluation_step` (the data step for
    100 Hz models); a predictor that cannot run on a flight is skipped there with its reason.
    """
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps: expected an integer >= 1, got {steps}")
    if not flights:
        raise ValueError("flights: expected at least one flight to evaluate")
    step_s = evaluation_step(predictors, flights) if step_s is None else float(step_s)
    norms: dict = {name: {} for name in predictors}
    skipped: dict = {}
    for i, flight in enumerate(flights):
        if progress:
            print(f"[{i + 1}/{len(flights)}] {flight.name} (nanobench metric)", file=sys.stderr)
        for name, (bound, u, compare_every, step_every) in bind_all(predictors, flight, step_s, skipped):
            norms[name][i] = flight_error_norms(bound, flight.t, flight.x, u, flight.dt, int(steps),
                                                compare_every=compare_every, step_every=step_every,
                                                start_every=start_every)
    return ErrorNormEvaluation(tuple(flights), int(steps), step_s, norms, skipped)


def format_error_norms(evaluation: ErrorNormEvaluation, table_steps=TABLE_STEPS) -> str:
    """Text table: one row per model and horizon; p [m], v [m/s], w [rad/s], attitude [rad] mean error
    norms over the finite windows, their count, and ``diverged in k of n windows`` where any diverged."""
    head = ["model", "H [s]", "p [m]", "v [m/s]", "w [rad/s]", "attitude [rad]", "finite windows", "diverged"]
    rows = [head]
    for m in evaluation.model_names:
        for h in (h for h in table_steps if h <= evaluation.steps):
            s = evaluation.summary(m, h)
            values = ["-" if s[q] is None else f"{s[q]:.4g}" for q in QUANTITIES]
            div = f"diverged in {s['diverged']} of {s['windows_total']} windows" if s["diverged"] else "0"
            rows.append([m, evaluation.key(h), *values, str(s["windows"]), div])
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    text = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    text.insert(1, "  ".join("-" * w for w in widths))
    text.insert(0, "NanoBench metric: mean error norm at the horizon, windows starting at every row "
                   "(finite windows only)")
    text.append(f"diverged: non-finite or |v| > {DIVERGED_V:g} m/s or |w| > {DIVERGED_W:g} rad/s at some "
                "step 1..h; such windows are counted, never averaged")
    return "\n".join(text)
