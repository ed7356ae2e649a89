"""Recorded MPC replays: the real problem's RTIs, fed again into any solver (``almpc bench mpc``, acados).

A *recording flight* flies a shipped trained model (Adaptive: online last layer + uncertainty
weights) on the simulator plant with a disturbance; a :class:`SolverRecorder` on its
:class:`~almpc.control.mpc.MPCSolver` keeps, call by call, everything that solver was given:

    per solve k:  shift_k (intervals moved before it; 0 = none), reset_k (warm start cleared first),
                  x0 (13,), x_ref (N+1, 13), u_ref (N, 4), state weights (N+1, 13),
                  last layer W (10, H), b (10,);  and its outputs u0 (4,), qp_iterations, status

A :class:`Replay` feeds the same sequence into a fresh solver of the same model and config, so the
timing is that of the flight's own QPs (active bounds where the flight had them), independent of the
flight runner; replayed into almpc it reproduces the recorded ``u0`` exactly (same code, same
inputs; tested). ``benchmarks/acados_side_by_side.py`` feeds the same arrays to acados.

Replays are recorded on first use and cached (``$ALMPC_CACHE_DIR/replays``, default
``~/.cache/almpc/replays``), keyed by the flight spec, the model file's bytes and the almpc
sources that decide the flight: a 10 s flight at 100 Hz is ~8 kB per solve (~8 MB), too large to
ship, and reproducible from its seed in ~20 s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from pathlib import Path

import numpy as np

CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class FlightSpec:
    """One recording flight: a shipped discrete model flown by ``controller`` (names as ``almpc fly``)."""

    vehicle: str = "paper250"
    scenario: str = "payload"
    reference: str = "circle"
    controller: str = "adaptive"
    duration: float = 10.0
    seed: int = 0

    @property
    def label(self) -> str:
        return f"{self.vehicle}/{self.controller}/{self.scenario}/{self.reference}"


# The default replays: the payload on the circle (bounds active on some QPs) and two aggressive
# references whose body rates exceed w_max (bounds active on most), the lemniscate with wind. Adaptive
# with the payload crashes on the lemniscate at 9 s and on the transposed parabola. The shipped
# Crazyflie model (thrust inputs, 10 ms step) is not a default either; its replay is the gusty hover
# (CRAZYFLIE_FLIGHT), solved with the flight's dynamics (the rigid body's input path, docs/models.md;
# with the network alone Adaptive crashed most Crazyflie flights, docs/mpc.md).
DEFAULT_FLIGHTS = (
    FlightSpec("paper250", "payload", "circle"),
    FlightSpec("paper250", "wind", "lemniscate"),
    FlightSpec("paper250", "default", "transposed_parabola"),
)
CRAZYFLIE_FLIGHT = FlightSpec("crazyflie", "wind_gust", "hover")


def parse_flights(text: str | None, *, duration: float = 10.0) -> tuple[FlightSpec, ...]:
    """Flights from a comma list: ``None``/"" = the defaults; an item is a reference name (the default
    flight on it, else ``paper250/default/<name>``) or ``vehicle/scenario/reference``."""
    if not duration > 0:
        raise ValueError(f"duration: expected > 0 s, got {duration}")
    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    if not items:
        return tuple(dataclasses.replace(f, duration=duration) for f in DEFAULT_FLIGHTS)
    out = []
    for item in items:
        parts = item.split("/")
        if len(parts) == 3:
            out.append(FlightSpec(*parts, duration=duration))
        elif len(parts) == 1:
            spec = next((f for f in DEFAULT_FLIGHTS if f.reference == item), FlightSpec(reference=item))
            out.append(dataclasses.replace(spec, duration=duration))
        else:
            raise ValueError(f"flights: expected 'reference' or 'vehicle/scenario/reference', got {item!r}")
    return tuple(out)


class SolverRecorder:
    """Records every ``reset``/``shift``/``solve`` of one :class:`MPCSolver` instance.

    ``attach`` shadows the three methods on that instance only (the class and every other solver
    are untouched, so nothing costs anything when no recorder is attached); ``detach`` removes them.
    """

    def __init__(self):
        self._pending_shift, self._pending_reset = 0.0, True
        self.rows: list[dict] = []

    def attach(self, solver) -> SolverRecorder:
        cls = type(solver)
        solver.reset = lambda: self._on_reset(cls.reset, solver)
        solver.shift = lambda intervals=1.0: self._on_shift(cls.shift, solver, intervals)
        solver.solve = lambda *a, **kw: self._on_solve(cls.solve, solver, *a, **kw)
        self._solver = solver
        return self

    def detach(self) -> None:
        for name in ("reset", "shift", "solve"):
            self._solver.__dict__.pop(name, None)

    def _on_reset(self, reset, solver):
        self._pending_shift, self._pending_reset = 0.0, True
        reset(solver)

    def _on_shift(self, shift, solver, intervals):
        if solver.guess is not None and intervals > 0:  # what the solver does with it
            if self._pending_shift:
                raise RuntimeError("SolverRecorder: two shifts between solves are not recorded")
            self._pending_shift = float(intervals)
        shift(solver, intervals)

    def _on_solve(self, solve, solver, x0, x_ref, u_ref, state_weights=None, last_layer=None):
        res = solve(solver, x0, x_ref, u_ref, state_weights=state_weights, last_layer=last_layer)
        N = solver.config.N
        weights = (solver.config.stage_state_weights if state_weights is None
                   else np.broadcast_to(np.asarray(state_weights, float), (N + 1, 13)))
        W, b = solver._params(last_layer)
        self.rows.append({"shift": self._pending_shift, "reset": self._pending_reset,
                          "x0": np.array(x0, float), "x_ref": np.array(x_ref, float),
                          "u_ref": np.array(u_ref, float), "weights": np.array(weights, float),
                          "W": np.array(W, float), "b": np.array(b, float), "u0": res.u0.copy(),
                          "qp_iterations": res.qp_iterations, "status": res.status.value})
        self._pending_shift, self._pending_reset = 0.0, False
        return res

    def arrays(self) -> dict[str, np.ndarray]:
        if not self.rows:
            raise RuntimeError("SolverRecorder: nothing recorded")
        return {k: np.array([r[k] for r in self.rows]) for k in self.rows[0]}


@dataclasses.dataclass(frozen=True, eq=False)
class Replay:
    """A recorded solve sequence (arrays with a leading axis of K solves; see the module doc)."""

    spec: FlightSpec
    arrays: dict
    other_model: object = None  # :meth:`with_model`: another network fed the same sequence

    def __len__(self) -> int:
        return len(self.arrays["x0"])

    @property
    def model(self):
        if self.other_model is not None:
            return self.other_model
        from almpc.models import shipped_model

        return shipped_model(self.spec.vehicle, "discrete")

    def with_model(self, model) -> Replay:
        """The same solve sequence (states, references, stage weights, shifts) for another network of the
        same vehicle and step (e.g. Table VI's architectures): its own last layer in every solve, since
        the recorded layers have the shipped network's width. Its MPC inputs are then those of a
        flight of the shipped model, not of its own (the bounds go active where they did)."""
        K = len(self)
        W, b = model.last_layer
        arrays = {**self.arrays, "W": np.broadcast_to(W, (K, *W.shape)).copy(),
                  "b": np.broadcast_to(b, (K, *b.shape)).copy()}
        return dataclasses.replace(self, arrays=arrays, other_model=model)

    def config(self, **overrides):
        """The recording flight's :class:`MPCConfig` (the controller's defaults for that vehicle)."""
        from almpc.control.mpc import MPCConfig
        from almpc.systems.vehicles import get_vehicle

        return MPCConfig.for_vehicle(get_vehicle(self.spec.vehicle), **overrides)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, spec=np.array(list(dataclasses.astuple(self.spec)), dtype=object).astype(str),
                 **self.arrays)
        os.replace(tmp, path)  # atomic: parallel first uses are safe

    @classmethod
    def load(cls, path: Path, spec: FlightSpec) -> Replay:
        with np.load(path) as f:
            return cls(spec, {k: f[k] for k in f.files if k != "spec"})


def record_flight(spec: FlightSpec) -> Replay:
    """Fly ``spec`` (current flight API; the only function that knows it) with a recorder attached."""
    from almpc.flight import FlightSetup, build, fly

    setup = FlightSetup(controller=spec.controller, scenario=spec.scenario, reference=spec.reference,
                        vehicle=spec.vehicle, duration=spec.duration, seed=spec.seed)
    flight = build(setup)
    recorder = SolverRecorder().attach(flight.controller.solver)
    try:
        result = fly(setup, flight=flight)
    finally:
        recorder.detach()
    if not result.completed:
        raise RuntimeError(f"recording flight {spec.label} crashed: {result.crash_reason}")
    return Replay(spec, {**recorder.arrays(), "position_rmse_m": np.array(result.position_rmse_m)})


def _cache_key(spec: FlightSpec) -> str:
    """Spec + model file + the sources that decide the recorded flight (any change: a new recording)."""
    import almpc

    root = Path(almpc.__file__).parent
    h = hashlib.sha256(f"{CACHE_VERSION}{dataclasses.astuple(spec)}".encode())
    h.update((root / "assets" / "models" / f"{spec.vehicle}_discrete.npz").read_bytes())
    for sub in ("control", "sim", "systems", "models", "uncertainty", "learning", "flight", "trajectories"):
        for f in sorted((root / sub).rglob("*.py")):
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("ALMPC_CACHE_DIR")
    return (Path(base) if base else Path.home() / ".cache" / "almpc") / "replays"


def load_or_record(spec: FlightSpec, *, cache: Path | None = None, log=None) -> Replay:
    """The cached replay of ``spec``, recorded first if missing (``log(msg)`` told how long)."""
    path = (cache or cache_dir()) / f"{spec.vehicle}_{spec.scenario}_{spec.reference}_{_cache_key(spec)}.npz"
    if path.exists():
        return Replay.load(path, spec)
    t0 = time.perf_counter()
    replay = record_flight(spec)
    replay.save(path)
    if log is not None:
        log(f"recorded {spec.label}: {len(replay)} solves in {time.perf_counter() - t0:.1f} s -> {path}")
    return replay


class _TimedDynamics:
    """Wraps a dynamics object: time spent in ``linearize`` (the split of the solver's ``linearize``)."""

    def __init__(self, dynamics):
        self._d, self.seconds = dynamics, 0.0

    def __getattr__(self, name):
        return getattr(self._d, name)

    def linearize(self, X, U, params=None):
        t0 = time.perf_counter()
        out = self._d.linearize(X, U, params)
        self.seconds += time.perf_counter() - t0
        return out


def make_solver(replay: Replay, **config_overrides):
    """A fresh :class:`MPCSolver` of the replay's model and config (the flight's dynamics: with the
    rigid body's input path for a model trained on real logs), its dynamics timed."""
    from almpc.control.controllers import planning_dynamics
    from almpc.control.mpc import MPCSolver
    from almpc.systems.vehicles import get_vehicle

    dynamics = planning_dynamics(replay.model, get_vehicle(replay.spec.vehicle))
    solver = MPCSolver(replay.config(**config_overrides), dynamics)
    solver.dynamics = _TimedDynamics(solver.dynamics)
    return solver


def replay_steps(solver, replay: Replay, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
    """Feed recorded solves ``start..stop-1`` into ``solver`` (in order; a later call goes on from
    ``stop`` with the solver's warm start as it is). Per solve: seconds of ``solve`` (``total``) and
    of its parts (``lin``: the dynamics' ``linearize``; ``asm``: the rest of the solver's
    ``linearize`` timing, i.e. building the QP; ``qp``), IPM iterations, ``|u0 - recorded u0|``
    (max over the 4 inputs) and the status."""
    a = replay.arrays
    stop = len(replay) if stop is None else stop
    n = stop - start
    out = {k: np.empty(n) for k in ("total", "lin", "asm", "qp", "iterations", "du")}
    out["status"] = np.empty(n, dtype=object)
    timed = solver.dynamics if isinstance(solver.dynamics, _TimedDynamics) else None
    for j, k in enumerate(range(start, stop)):
        if a["reset"][k]:
            solver.reset()
        elif a["shift"][k]:
            solver.shift(float(a["shift"][k]))
        if timed is not None:
            timed.seconds = 0.0
        t0 = time.perf_counter()
        res = solver.solve(a["x0"][k], a["x_ref"][k], a["u_ref"][k], state_weights=a["weights"][k],
                           last_layer=(a["W"][k], a["b"][k]))
        out["total"][j] = time.perf_counter() - t0
        t_lin = timed.seconds if timed is not None else np.nan
        out["lin"][j], out["asm"][j] = t_lin, res.timings["linearize"] - t_lin
        out["qp"][j] = res.timings["qp"]
        out["iterations"][j] = res.qp_iterations
        out["du"][j] = np.max(np.abs(res.u0 - a["u0"][k]))
        out["status"][j] = res.status.value
    return out


def summarize_replay(steps: dict[str, np.ndarray], warmup: int, label: str = "") -> dict:
    """Statistics of :func:`replay_steps`' arrays (all solves of one replay) after ``warmup`` solves.

    Medians/p99 in ms of the RTI and medians of its split, the share of solves whose QP needed the
    IPM (the unconstrained minimiser broke a bound: bounds active), mean IPM iterations, statuses
    (all solves) and the largest ``|u0 - recorded u0|`` (all solves).
    """
    K = len(steps["total"])
    if not 0 <= warmup < K:
        raise ValueError(f"warmup: expected 0 <= warmup < {K} (the replay's solves), got {warmup}")
    s = slice(warmup, K)
    ms = lambda v: float(np.median(v[s]) * 1e3)  # noqa: E731
    it = steps["iterations"][s]
    names, counts = np.unique(steps["status"].astype(str), return_counts=True)
    return {"replay": label, "solves": K - warmup, "warmup": warmup,
            "rti_ms_median": ms(steps["total"]),
            "rti_ms_p99": float(np.percentile(steps["total"][s], 99) * 1e3),
            "linearize_ms_median": ms(steps["lin"]), "assembly_ms_median": ms(steps["asm"]),
            "qp_ms_median": ms(steps["qp"]), "active_bounds_share": float(np.mean(it > 0)),
            "qp_ipm_iterations_mean": float(np.mean(it)),
            "qp_ipm_iterations_mean_when_active": float(np.mean(it[it > 0])) if np.any(it > 0) else 0.0,
            "u0_max_abs_diff": float(np.max(steps["du"])),
            "u0_median_abs_diff": float(np.median(steps["du"])),
            "statuses": {str(k): int(v) for k, v in zip(names, counts, strict=True)}}


def replay_into(solver, replay: Replay, *, warmup: int = 100) -> dict:
    """The whole recorded sequence fed into ``solver`` (:func:`replay_steps`), summarised
    (:func:`summarize_replay`)."""
    if not 0 <= warmup < len(replay):
        raise ValueError(f"warmup: expected 0 <= warmup < {len(replay)} (the replay's solves), got {warmup}")
    return summarize_replay(replay_steps(solver, replay), warmup, replay.spec.label)


# --------------------------------------------------------------- the whole control step, replayed --
def make_controller_for(replay: Replay, controller: str | None = None, qp_backend: str | None = None):
    """The recording flight's controller (``controller`` overrides its name, e.g. ``"nominal"``), built as
    the flight built it (:func:`almpc.flight.build`) but without the per-step diagnostics that a flight
    record logs (``diagnostics=False``, as ``almpc bench control``), its MPC on ``qp_backend`` when given."""
    from almpc.flight import FlightSetup, build

    spec = replay.spec
    setup = FlightSetup(controller=controller or spec.controller, scenario=spec.scenario,
                        reference=spec.reference, vehicle=spec.vehicle, duration=spec.duration,
                        seed=spec.seed, options={"diagnostics": False})
    ctrl = build(setup, model=replay.other_model).controller
    if qp_backend is not None:
        ctrl.inner.solver.use_qp_backend(qp_backend)
    ctrl.reset(replay.arrays["x0"][0])
    return ctrl


def control_steps(controller, replay: Replay, start: int = 0, stop: int | None = None,
                  control_dt: float = 0.01) -> dict[str, np.ndarray]:
    """Feed the recorded flight's state estimates (each solve's ``x0``, one per control period) into a
    whole controller (:meth:`step` at ``t = k control_dt``), then its recorded ``u0`` as the applied
    thrusts (``observe_applied_input``, as the flight loop reports the motors' thrusts).

    The learner therefore sees the flight's states, so its updates, the UT and the MPC do the work of
    that flight (its references, its active bounds); the MPC's inputs are close to, not equal to, the
    recording's (the measured thrusts of the flight are not recorded). Per step: seconds of the whole
    ``step`` (``total``), of the learner ``update``, the ``unscented`` transform + weights and the
    ``mpc``, the QP's IPM iterations and ``du``, ``max |u0 - recorded u0|`` [N]."""
    a = replay.arrays
    stop = len(replay) if stop is None else stop
    out = {k: np.empty(stop - start) for k in ("total", "update", "unscented", "mpc", "iterations", "du")}
    for j, k in enumerate(range(start, stop)):
        t0 = time.perf_counter()
        controller.step(k * control_dt, a["x0"][k])
        out["total"][j] = time.perf_counter() - t0
        timings = controller.diagnostics["timings"]
        for key in ("update", "unscented", "mpc"):
            out[key][j] = timings[key]
        res = controller.inner.diagnostics["result"]
        out["iterations"][j] = res.qp_iterations
        out["du"][j] = np.max(np.abs(res.u0 - a["u0"][k]))
        if hasattr(controller, "observe_applied_input"):
            controller.observe_applied_input(a["u0"][k])
    return out


def summarize_control(steps: dict[str, np.ndarray], warmup: int) -> dict:
    """Median and p99 [ms] of the whole step after ``warmup`` steps, medians of its parts, mean IPM it."""
    s = slice(warmup, len(steps["total"]))
    out = {"steps": len(steps["total"]) - warmup,
           "step_ms_median": float(np.median(steps["total"][s]) * 1e3),
           "step_ms_p99": float(np.percentile(steps["total"][s], 99) * 1e3),
           "qp_ipm_iterations_mean": float(np.mean(steps["iterations"][s]))}
    for key in ("update", "unscented", "mpc"):
        out[f"{key}_ms_median"] = float(np.median(steps[key][s]) * 1e3)
    return out
