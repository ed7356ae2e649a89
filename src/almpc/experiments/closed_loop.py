"""Closed-loop runner: controller + plant + reference -> a log of everything and the paper's metrics.

    result = run(controller, plant, ref, duration=20.0, out="runs/adaptive_payload")
    result.position_rmse_m, result.crashed, result.summary()

Each control period (the loop itself: :func:`almpc.closed_loop.fly_steps`, shared with
``almpc sim``): ``command = controller.step(t, x_est)``; ``x_est = plant.step(command,
augment=controller.augment)``; ``controller.observe_applied_input(plant.info["commanded_thrusts"])``.
Logged per step (arrays with a leading time axis ``T``): time, true state, estimate, desired
state, command thrusts (the MPC's ``u0``), the plant's actual rotor thrusts, forward error, the UT
covariance's diagonal, the state weights and the step's timings (prediction, update, unscented,
mpc, total) [s].

Metrics (paper, Sec. V): the position error ``e_t = p_t - p_des,t`` of the *true* state;
``RMSE_t = sqrt(|e_t|^2 / 3)`` per step (the paper's formula over the 3 components) and
``CRMSE_t = sum_{i<=t} RMSE_i``; ``position_rmse_m = sqrt(mean_t |e_t|^2)`` over the run (the
usual Euclidean RMSE, what the tables report). Crash: a non-finite state, the vehicle more than
``max_position_error`` from the reference or outside ``bounds``, or ground contact; the run
stops at the first crash and keeps what it logged (the ``.npz`` is written in a ``finally``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

# CrashLimits lives with the stepping loop (almpc.closed_loop) and is re-exported here
from almpc.closed_loop import CrashLimits, fly_steps, stop_on_crash
from almpc.systems.state import NDX, NX, P

TIMING_KEYS = ("prediction", "update", "unscented", "mpc", "total")
# Optional per-step diagnostics a controller may report (key -> width; 0: scalar), NaN when absent:
# x_t ⊟ (one-step prediction of x_t made k steps earlier) [tangent], ||theta - theta_0||, HPIPM
# iterations (0: unconstrained pass held), MPC status ok (1/0), and the plan's state one interval ahead.
EXTRA_WIDTHS = {"forward_error_tangent": NDX, "last_layer_change": 0, "qp_iterations": 0, "mpc_ok": 0,
                "x_plan_next": NX}


@dataclasses.dataclass(eq=False)
class FlightResult:
    """Everything one closed-loop flight logged; arrays have ``T`` rows (one per control step)."""

    t: np.ndarray
    x_true: np.ndarray
    x_est: np.ndarray
    x_des: np.ndarray
    u_cmd: np.ndarray
    rotor_thrusts: np.ndarray
    forward_error: np.ndarray
    sigma_diag: np.ndarray
    state_weights: np.ndarray
    timings: dict
    crashed: bool
    crash_reason: str
    controller: str
    scenario: str
    reference: str
    control_dt: float
    extras: dict = dataclasses.field(default_factory=dict)  # EXTRA_WIDTHS key -> (T,) or (T, width)

    @property
    def position_error(self) -> np.ndarray:
        """``(T,)`` |p_true - p_des| [m]."""
        return np.linalg.norm(self.x_true[:, P] - self.x_des[:, P], axis=1)

    @property
    def position_rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.position_error**2))) if len(self.t) else float("nan")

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
        return float(len(self.t) * self.control_dt)

    def window_rmse(self, start: float, stop: float | None = None) -> float:
        """Position RMSE [m] over ``start <= t < stop`` (NaN when empty)."""
        mask = (self.t >= start) & (self.t < (np.inf if stop is None else stop))
        e = self.position_error[mask]
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    def timing_ms(self) -> dict:
        """Median and p99 [ms] of each logged timing."""
        out = {}
        for key, values in self.timings.items():
            v = np.asarray(values) * 1e3
            if v.size:
                out[key] = {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))}
        return out

    def summary(self) -> dict:
        fe = self.forward_error[np.isfinite(self.forward_error)]
        return {
            "controller": self.controller, "scenario": self.scenario, "reference": self.reference,
            "position_rmse_m": self.position_rmse_m, "crashed": self.crashed,
            "crash_reason": self.crash_reason,
            "duration_s": self.duration_s, "steps": int(len(self.t)),
            "final_crmse_m": float(self.crmse[-1]) if len(self.t) else float("nan"),
            "forward_error_mean": float(np.mean(fe)) if fe.size else float("nan"),
            "step_total_ms_median": self.timing_ms().get("total", {}).get("median_ms", float("nan")),
        }

    def save(self, path) -> Path:
        """Write all arrays and the summary to ``<path>.npz`` (atomic rename)."""
        path = Path(path).with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        arrays.update({f"timing_{k}": np.asarray(v) for k, v in self.timings.items()})
        arrays.update({f"extra_{k}": np.asarray(v) for k, v in self.extras.items()})
        np.savez(tmp, summary=json.dumps(self.summary()), **arrays)
        tmp.replace(path)
        return path


class _Log:
    """Per-step rows, turned into a :class:`FlightResult` at the end (or after a failure)."""

    def __init__(self):
        names = ("t", "x_true", "x_est", "x_des", "u_cmd", "rotor_thrusts", "forward_error", "sigma_diag",
                 "state_weights")
        self.rows: dict[str, list] = {k: [] for k in names}
        self.timings: dict[str, list] = {k: [] for k in TIMING_KEYS}
        self.extras: dict[str, list] = {k: [] for k in EXTRA_WIDTHS}

    def append(self, **row) -> None:
        for key, value in row.items():
            self.rows[key].append(value)

    def result(self, **meta) -> FlightResult:
        widths = {"x_true": NX, "x_est": NX, "x_des": NX, "u_cmd": 4, "rotor_thrusts": 4, "sigma_diag": NDX,
                  "state_weights": NX}
        arrays = {k: (np.array(v, float) if v else np.zeros((0, widths[k])) if k in widths else np.zeros(0))
                  for k, v in self.rows.items()}
        timings = {k: np.array(v, float) for k, v in self.timings.items()}
        extras = {k: np.array(v, float).reshape((len(v),) + ((EXTRA_WIDTHS[k],) if EXTRA_WIDTHS[k] else ()))
                  for k, v in self.extras.items()}
        return FlightResult(**arrays, timings=timings, extras=extras, **meta)


def initial_state(vehicle, ref) -> np.ndarray:
    """The reference's state at ``t = 0`` (hover at its start point)."""
    from almpc.control.flatness import FlatnessPlanner

    x_des, _ = FlatnessPlanner(vehicle).plan(ref, np.array([0.0]))
    return x_des[0]


def run(controller, plant, ref, duration: float, *, x0=None, limits: CrashLimits | None = None,
        out=None, labels: dict | None = None, progress=None) -> FlightResult:
    """Fly ``controller`` on ``plant`` along ``ref`` for ``duration`` [s].

    The step itself is :func:`almpc.closed_loop.fly_steps` (shared with ``almpc sim``); what is
    particular to this runner: ``x0`` defaults to the planned state at t = 0; each step is logged
    *before* the plant step (the controller's ``diagnostics`` of the step, ``rotor_thrusts`` from
    ``plant.info`` of the previous step); the controller's own ``augment`` goes to ``plant.step``
    and its ``observe_applied_input`` is called; the run stops at the first crash of ``limits``.

    Args:
        controller: a :class:`almpc.control.base.Controller`; its optional ``augment`` attribute is
            passed to ``plant.step`` (L1), its optional ``diagnostics`` dict is logged, and its
            optional ``observe_applied_input(thrusts (4,))`` gets the thrusts the plant sent to the
            motors during each step (``plant.info["commanded_thrusts"]``).
        plant: a single-vehicle :class:`almpc.sim.Plant`.
        ref: the reference (``ref.flat(t)``); positions are compared with ``ref.flat(t).pos``.
        duration: [s] flight time.
        x0: initial true state ``(13,)``; default: the reference's state at t = 0.
        limits: crash limits. out: write ``<out>.npz`` (also when the run raises).
        labels: ``controller``, ``scenario``, ``reference`` names for the log.
        progress: optional ``callable(step, steps)``, after each step that did not crash.
    """
    from almpc.control.flatness import FlatnessPlanner

    if not duration > 0:
        raise ValueError(f"duration: expected > 0 s, got {duration}")
    limits = CrashLimits() if limits is None else limits
    labels = dict(labels or {})
    planner = FlatnessPlanner(plant.vehicle)
    x0 = initial_state(plant.vehicle, ref) if x0 is None else np.asarray(x0, float)
    steps = int(round(duration / plant.control_dt))
    times = np.arange(steps) * plant.control_dt
    x_des_all, _ = planner.plan(ref, times)
    log = _Log()
    crash = ""
    meta = dict(controller=labels.get("controller", getattr(controller, "name", type(controller).__name__)),
                scenario=labels.get("scenario", ""),
                reference=labels.get("reference", getattr(ref, "name", "")),
                control_dt=float(plant.control_dt))
    result = None
    try:
        outcome = fly_steps(plant, controller, x0, steps, report_applied_input=True,
                            stop=stop_on_crash(plant, x_des_all, limits),
                            on_command=lambda s: _log_step(log, controller, plant, s.t, s.x_est,
                                                           x_des_all[s.k], s.command, s.x_true),
                            progress=progress)
        crash = outcome.stop_reason
    finally:
        result = log.result(crashed=bool(crash), crash_reason=crash, **meta)
        if out is not None:
            result.save(out)
    return result


def _log_step(log: _Log, controller, plant, t, x_est, x_des, command, x_true) -> None:
    diag = getattr(controller, "diagnostics", None) or {}
    u_cmd = diag.get("u0", getattr(command, "thrusts", np.full(4, np.nan)))
    sigma = diag.get("Sigma")
    weights = diag.get("state_weights")
    log.append(t=t, x_true=x_true, x_est=np.array(x_est, float), x_des=x_des,
               u_cmd=np.asarray(u_cmd, float), rotor_thrusts=np.asarray(plant.info["rotor_thrusts"], float),
               forward_error=float(diag.get("forward_error", np.nan)),
               sigma_diag=np.full(NDX, np.nan) if sigma is None else np.diag(sigma),
               state_weights=np.full(NX, np.nan) if weights is None else np.asarray(weights, float))
    timings = diag.get("timings", {})
    for key in TIMING_KEYS:
        log.timings[key].append(float(timings.get(key, np.nan)))
    for key, width in EXTRA_WIDTHS.items():
        value = diag.get(key)
        log.extras[key].append(np.full(max(width, 1), np.nan) if value is None else np.asarray(value, float))


def plot(result: FlightResult, path) -> Path:
    """PNG: position vs reference, position error with CRMSE, forward error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, name in enumerate("xyz"):
        axes[0].plot(result.t, result.x_true[:, i], label=f"{name}")
        axes[0].plot(result.t, result.x_des[:, i], "--", color=axes[0].lines[-1].get_color())
    axes[0].set_ylabel("position [m]")
    axes[0].legend(loc="upper right")
    axes[1].plot(result.t, result.position_error)
    axes[1].set_ylabel("|e_p| [m]")
    axes[2].semilogy(result.t, result.forward_error)
    axes[2].set_ylabel("forward error")
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(f"{result.controller} / {result.scenario} / {result.reference}: "
                      f"RMSE {result.position_rmse_m:.3f} m{' (crashed)' if result.crashed else ''}")
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_diagnostics(results: list[FlightResult], path, *, saturation: float | None = None) -> Path:
    """PNG comparing flights: position error, forward error per tangent block (p, v, theta, w),
    last-layer change ``||theta - theta_0||``, QP iterations, commanded thrusts (with the
    ``saturation`` line [N])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 2, figsize=(12, 11), sharex=True)
    blocks = {"p [m]": slice(0, 3), "v [m/s]": slice(3, 6), "theta [rad]": slice(6, 9),
              "w [rad/s]": slice(9, 12)}
    for r in results:
        label = f"{r.controller}/{r.scenario}"
        axes[0, 0].plot(r.t, r.position_error, label=label)
        fe = r.extras.get("forward_error_tangent")
        block_axes = (axes[0, 1], axes[1, 0], axes[1, 1], axes[2, 0])
        for ax, (name, s) in zip(block_axes, blocks.items(), strict=True):
            if fe is not None and fe.size:
                ax.semilogy(r.t, np.linalg.norm(fe[:, s], axis=1), label=label)
            ax.set_ylabel(f"|forward error| {name}")
        for key, ax, ylabel in (("last_layer_change", axes[2, 1], "||theta - theta_0||"),
                                ("qp_iterations", axes[3, 0], "QP iterations")):
            if key in r.extras and r.extras[key].size:
                ax.plot(r.t, r.extras[key], label=label)
            ax.set_ylabel(ylabel)
        axes[3, 1].plot(r.t, r.u_cmd.max(axis=1), label=f"{label} max")
        axes[3, 1].plot(r.t, r.u_cmd.min(axis=1), "--", color=axes[3, 1].lines[-1].get_color())
    if saturation is not None:
        axes[3, 1].axhline(saturation, color="k", lw=0.8)
    axes[0, 0].set_ylabel("|p - p_des| [m]")
    axes[3, 1].set_ylabel("commanded rotor thrust [N]")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[3]:
        ax.set_xlabel("t [s]")
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
