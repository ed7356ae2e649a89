"""One record of a flight: every control step, the failure counters, a summary, Parquet and npz.

    record = fly(FlightSetup("adaptive", "payload", "circle"))
    record.summary()                 # strict-JSON dict: status, RMSE, counters, timings
    record.to_npz("runs/a.npz"); record.to_parquet("runs/a.parquet")

Per step ``k`` (arrays with ``T`` rows; the row is written after the plant step, so ``u_applied``
and ``rotor_thrusts`` are what the plant did *during* step ``k``):

    t               (T,)      s      start of the step
    x_true          (T, 13)   SI     true state at t (world p, v; q_WB [w,x,y,z]; body w)
    x_raw           (T, 13)   SI     the plant's estimate at t (before the guard)
    x_est           (T, 13)   SI     the estimate the controller saw (after the guard)
    estimate_status (T,)      -      0 ok, 1 quaternion renormalised, 2 rejected (replaced), 3 stale (held)
    x_des, u_des    (T, 13), (T, 4)  flatness-planned desired state and rotor thrusts [N]
    command         (T, 4)    N / N, rad/s   rotor thrusts, or collective thrust + body rates
    u_cmd           (T, 4)    N      the controller's rotor-thrust plan u0 (MPC) or command
    u_applied       (T, 4)    N      thrusts sent to the motors during the step, after clipping
    rotor_thrusts   (T, 4)    N      actual rotor thrusts after the motor lag, end of the step
    forward_error   (T,)      -      the learner's squared one-step forward error (NaN if none)
    sigma_diag      (T, 12)   -      diagonal of the UT covariance (NaN without UA)
    state_weights   (T, 13)   -      stage state weights of the MPC
    timings[key]    (T,)      s      prediction, update, unscented, mpc, total
    extras[key]     (T, ...)  -      forward_error_tangent, last_layer_change, qp_iterations,
                                     mpc_ok, x_plan_next (see EXTRA_WIDTHS)

Status: ``completed`` (all steps flown), ``crashed`` (a crash limit hit; ``crash_reason``,
``crash_time_s``), ``interrupted`` (Ctrl-C), ``failed`` (an exception; ``error``). Counters
(``counters``, cumulative over the flight): the loop's estimate guard (``estimates_*``,
``applied_input_nonfinite``) and the controller's own (``mpc_<status>``, ``fallback_commands``,
``learner_*``); docs/flight.md says what each means. Metrics (paper, Sec. V): ``e_t = p_t -
p_des,t`` of the true state; ``position_rmse_m = sqrt(mean_t |e_t|^2)``; the paper's per-step
``RMSE_t = |e_t| / sqrt(3)`` and ``CRMSE_t = sum_{i<=t} RMSE_i``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from almpc.io import atomic_path, dumps_strict, json_safe  # noqa: F401 (json_safe re-exported)
from almpc.systems.commands import CollectiveThrustBodyRates, RotorThrusts
from almpc.systems.state import NDX, NX, STATE_NAMES, P

TIMING_KEYS = ("prediction", "update", "unscented", "mpc", "total")
# Optional per-step diagnostics a controller may report (key -> width; 0: scalar), NaN when absent:
# x_t ⊟ (one-step prediction of x_t made k steps earlier) [tangent], ||theta - theta_0||, HPIPM
# iterations (0: unconstrained pass held), MPC status ok (1/0), and the plan's state one interval ahead.
EXTRA_WIDTHS = {
    "forward_error_tangent": NDX,
    "last_layer_change": 0,
    "qp_iterations": 0,
    "mpc_ok": 0,
    "x_plan_next": NX,
}
STATUSES = ("completed", "crashed", "interrupted", "failed")
# counters that count events, not failures (besides every ``*success`` key, and every
# ``*_longest_run``: the length in steps of the longest run of a failure counted under its own key);
# the Kalman learner's extrapolated updates are most of its updates on any moving flight, and an
# injected fault is the user's event (what it causes has its own counters)
NOT_FAILURES = ("learner_extrapolated_updates", "faults_injected")


def is_failure_counter(key: str) -> bool:
    """Whether the counter ``key`` counts failures (see :data:`NOT_FAILURES`)."""
    return not key.endswith(("success", "_longest_run")) and key not in NOT_FAILURES


def failure_counts(counters: dict) -> dict:
    """The failure counters of ``counters`` that are not 0 (:func:`is_failure_counter`): what the CLI
    warns about, the plot's title and the faults table list."""
    return {k: v for k, v in counters.items() if v and is_failure_counter(k)}


_ARRAYS = {
    "t": 0,
    "x_true": NX,
    "x_raw": NX,
    "x_est": NX,
    "estimate_status": 0,
    "x_des": NX,
    "u_des": 4,
    "command": 4,
    "u_cmd": 4,
    "u_applied": 4,
    "rotor_thrusts": 4,
    "forward_error": 0,
    "sigma_diag": NDX,
    "state_weights": NX,
}


@dataclasses.dataclass(eq=False)
class FlightRecord:
    """Everything one closed-loop flight logged (see the module docstring for the arrays)."""

    t: np.ndarray
    x_true: np.ndarray
    x_raw: np.ndarray
    x_est: np.ndarray
    estimate_status: np.ndarray
    x_des: np.ndarray
    u_des: np.ndarray
    command: np.ndarray
    u_cmd: np.ndarray
    u_applied: np.ndarray
    rotor_thrusts: np.ndarray
    forward_error: np.ndarray
    sigma_diag: np.ndarray
    state_weights: np.ndarray
    timings: dict
    extras: dict
    status: str
    controller: str
    scenario: str
    reference: str
    control_dt: float
    crash_reason: str = ""
    crash_time_s: float | None = None
    error: str = ""
    command_kind: str = ""
    counters: dict = dataclasses.field(default_factory=dict)
    learner_finite: bool | None = None
    meta: dict = dataclasses.field(default_factory=dict)  # the setup, model, versions, command line

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"FlightRecord.status: expected one of {STATUSES}, got {self.status!r}")

    # --- metrics -----------------------------------------------------------------------------------
    @property
    def crashed(self) -> bool:
        return self.status == "crashed"

    @property
    def interrupted(self) -> bool:
        return self.status == "interrupted"

    @property
    def completed(self) -> bool:
        return self.status == "completed"

    @property
    def position_error(self) -> np.ndarray:
        """``(T,)`` |p_true - p_des| [m]."""
        return np.linalg.norm(self.x_true[:, P] - self.x_des[:, P], axis=1)

    @property
    def position_rmse_m(self) -> float:
        return _rms(self.position_error)

    @property
    def rmse_per_step(self) -> np.ndarray:
        """The paper's per-step RMSE over the 3 position components ``(T,)`` [m]."""
        return self.position_error / np.sqrt(3.0)

    @property
    def crmse(self) -> np.ndarray:
        """The paper's cumulative RMSE ``(T,)`` [m]."""
        return np.cumsum(self.rmse_per_step)

    @property
    def duration_s(self) -> float:
        """[s] flown."""
        return float(len(self.t) * self.control_dt)

    def window_rmse(self, start: float, stop: float | None = None) -> float:
        """Position RMSE [m] over ``start <= t < stop`` (NaN when empty)."""
        mask = (self.t >= start) & (self.t < (np.inf if stop is None else stop))
        return _rms(self.position_error[mask])

    def timing_ms(self) -> dict:
        """Median and p99 [ms] of each logged timing (finite values only)."""
        out = {}
        for key, values in self.timings.items():
            v = np.asarray(values, float) * 1e3
            v = v[np.isfinite(v)]
            if v.size:
                out[key] = {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))}
        return out

    def summary(self) -> dict:
        """The flight in one strict-JSON dict (None where a number does not exist)."""
        fe = self.forward_error
        finite_fe = fe[np.isfinite(fe)]
        total = self.timing_ms().get("total", {})
        half = self.t[-1] / 2 if len(self.t) else 0.0
        return json_safe(
            {
                "controller": self.controller,
                "scenario": self.scenario,
                "reference": self.reference,
                "vehicle": self.meta.get("vehicle"),
                "plant": self.meta.get("plant"),
                "seed": self.meta.get("seed"),
                "status": self.status,
                "completed": self.completed,
                "crashed": self.crashed,
                "interrupted": self.interrupted,
                "crash_reason": self.crash_reason,
                "crash_time_s": self.crash_time_s,
                "error": self.error,
                "position_rmse_m": self.position_rmse_m,
                "rmse_second_half_m": self.window_rmse(half),
                "max_position_error_m": float(np.max(self.position_error)) if len(self.t) else None,
                "duration_s": self.meta.get("duration"),
                "flown_s": self.duration_s,
                "steps": int(len(self.t)),
                "final_crmse_m": float(self.crmse[-1]) if len(self.t) else None,
                "forward_error_mean": float(np.mean(finite_fe)) if finite_fe.size else None,
                "forward_error_steps": int(finite_fe.size),
                "forward_error_nonfinite_steps": int(np.sum(~np.isfinite(fe) & _learning_steps(self))),
                "step_total_ms_median": total.get("median_ms"),
                "step_total_ms_p99": total.get("p99_ms"),
                "counters": dict(self.counters),
                "learner_finite": self.learner_finite,
            }
        )

    # --- files -------------------------------------------------------------------------------------
    def to_npz(self, path: str | os.PathLike) -> Path:
        """Every array, the summary and the meta as ``.npz`` (atomic)."""
        path = Path(path).with_suffix(".npz")
        arrays = {name: getattr(self, name) for name in _ARRAYS}
        arrays.update({f"timing_{k}": np.asarray(v) for k, v in self.timings.items()})
        arrays.update({f"extra_{k}": np.asarray(v) for k, v in self.extras.items()})
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(
                    f,
                    summary=dumps_strict(self.summary()),
                    meta=dumps_strict(
                        {**self.meta, "control_dt": self.control_dt, "command_kind": self.command_kind}
                    ),
                    **arrays,
                )
        return path

    def to_parquet(self, path: str | os.PathLike) -> Path:
        """One row per step, columns named ``t``, ``px..wz`` (true), ``raw_*``, ``est_*``, ``ref_*``
        (13 each), ``estimate_status``, ``uref0..3``, ``cmd0..3``, ``ucmd0..3``, ``applied0..3``,
        ``rotor0..3``, ``forward_error``, ``timing_<key>``; the summary and meta as JSON in the
        schema metadata under ``almpc`` (atomic). Read back with :func:`read_parquet`."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns = self.columns()
        table = pa.table(columns)
        meta = {
            "summary": self.summary(),
            "meta": self.meta,
            "command_kind": self.command_kind,
            "columns": list(columns),
        }
        table = table.replace_schema_metadata({"almpc": dumps_strict(meta)})
        path = Path(path)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path

    def columns(self) -> dict[str, np.ndarray]:
        """The Parquet columns (see :meth:`to_parquet`), each ``(T,)``."""
        cols = {"t": self.t}
        for prefix, block in (
            ("", self.x_true),
            ("raw_", self.x_raw),
            ("est_", self.x_est),
            ("ref_", self.x_des),
        ):
            cols.update({prefix + n: block[:, j] for j, n in enumerate(STATE_NAMES)})
        cols["estimate_status"] = self.estimate_status.astype(np.int8)
        for prefix, block in (
            ("uref", self.u_des),
            ("cmd", self.command),
            ("ucmd", self.u_cmd),
            ("applied", self.u_applied),
            ("rotor", self.rotor_thrusts),
        ):
            cols.update({f"{prefix}{j}": block[:, j] for j in range(4)})
        cols["forward_error"] = self.forward_error
        cols.update({f"timing_{k}": np.asarray(v, float) for k, v in self.timings.items()})
        return cols


def read_npz(path: str | os.PathLike) -> FlightRecord:
    """A :class:`FlightRecord` written by :meth:`FlightRecord.to_npz` (arrays bit-identical)."""
    with np.load(Path(path), allow_pickle=False) as data:
        summary, meta = json.loads(str(data["summary"])), json.loads(str(data["meta"]))
        arrays = {name: data[name] for name in _ARRAYS}
        timings = {k[len("timing_") :]: data[k] for k in data.files if k.startswith("timing_")}
        extras = {k[len("extra_") :]: data[k] for k in data.files if k.startswith("extra_")}
    return FlightRecord(
        **arrays,
        timings=timings,
        extras=extras,
        status=summary["status"],
        controller=summary["controller"],
        scenario=summary["scenario"],
        reference=summary["reference"],
        control_dt=float(meta["control_dt"]),
        crash_reason=summary["crash_reason"],
        crash_time_s=summary["crash_time_s"],
        error=summary["error"],
        command_kind=meta.get("command_kind", ""),
        counters=summary["counters"],
        learner_finite=summary["learner_finite"],
        meta=meta,
    )


def read_parquet(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Columns and metadata (``summary``, ``meta``, ``command_kind``, ``columns``) of a record file."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(b"almpc")
    if raw is None:
        raise ValueError(f"flight log {path}: no 'almpc' metadata; expected a file written by FlightRecord")
    return {name: table.column(name).to_numpy() for name in table.column_names}, json.loads(raw)


def _rms(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _learning_steps(record: FlightRecord) -> np.ndarray:
    """Steps at which a forward error was expected (the learner had a full transition)."""
    fe = record.forward_error
    finite = np.flatnonzero(np.isfinite(fe))
    mask = np.zeros(len(fe), bool)
    if finite.size:
        mask[finite[0] :] = True
    return mask


class RecordBuilder:
    """Collects the rows of :class:`FlightRecord` step by step (a sink of the loop)."""

    def __init__(self, x_des: np.ndarray, u_des: np.ndarray):
        self._x_des, self._u_des = x_des, u_des
        self.rows: dict[str, list] = {k: [] for k in _ARRAYS}
        self.timings: dict[str, list] = {k: [] for k in TIMING_KEYS}
        self.extras: dict[str, list] = {k: [] for k in EXTRA_WIDTHS}
        self.command_kind = ""

    def __len__(self) -> int:
        return len(self.rows["t"])

    def append(self, step, controller) -> None:
        """One :class:`almpc.flight.loop.Step` and the controller's ``diagnostics`` of it."""
        diag = getattr(controller, "diagnostics", None) or {}
        command, kind = _command_values(step.command)
        self.command_kind = self.command_kind or kind
        sigma, weights = diag.get("Sigma"), diag.get("state_weights")
        info = step.info
        row = {
            "t": step.t,
            "x_true": step.x_true,
            "x_raw": step.x_raw,
            "x_est": step.estimate.x,
            "estimate_status": int(step.estimate.status),
            "x_des": self._x_des[step.k],
            "u_des": self._u_des[step.k],
            "command": command,
            "u_cmd": np.asarray(
                diag.get("u0", command if kind == "thrusts" else np.full(4, np.nan)), float
            ),
            "u_applied": np.asarray(info.get("commanded_thrusts", np.full(4, np.nan)), float),
            "rotor_thrusts": np.asarray(info.get("rotor_thrusts", np.full(4, np.nan)), float),
            "forward_error": float(diag.get("forward_error", np.nan)),
            "sigma_diag": np.full(NDX, np.nan) if sigma is None else np.diag(sigma),
            "state_weights": np.full(NX, np.nan) if weights is None else np.asarray(weights, float),
        }
        for key, value in row.items():
            self.rows[key].append(value)
        timings = diag.get("timings", {})
        for key in TIMING_KEYS:
            self.timings[key].append(float(timings.get(key, np.nan)))
        for key, width in EXTRA_WIDTHS.items():
            value = diag.get(key)
            self.extras[key].append(
                np.full(max(width, 1), np.nan) if value is None else np.asarray(value, float)
            )

    def finish(self, **fields) -> FlightRecord:
        arrays = {
            k: (np.array(v, float) if v else np.zeros((0, w) if w else 0))
            for (k, v), w in zip(self.rows.items(), _ARRAYS.values(), strict=True)
        }
        arrays["estimate_status"] = arrays["estimate_status"].astype(np.int8)
        timings = {k: np.array(v, float) for k, v in self.timings.items()}
        extras = {
            k: np.array(v, float).reshape((len(v),) + ((EXTRA_WIDTHS[k],) if EXTRA_WIDTHS[k] else ()))
            for k, v in self.extras.items()
        }
        return FlightRecord(
            **arrays, timings=timings, extras=extras, command_kind=self.command_kind, **fields
        )


def _command_values(command) -> tuple[np.ndarray, str]:
    if isinstance(command, RotorThrusts):
        return np.asarray(command.thrusts, float).reshape(4), "thrusts"
    if isinstance(command, CollectiveThrustBodyRates):
        return np.concatenate([[float(command.thrust)], np.asarray(command.body_rates, float)]), "rates"
    return np.full(4, np.nan), type(command).__name__
