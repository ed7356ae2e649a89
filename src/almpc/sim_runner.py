"""A small closed loop: reference + controller + plant -> a recorded flight (``almpc sim``/``collect``).

    plant = make_plant(vehicle, "payload", seed=0)
    ctrl = make_controller("geometric", vehicle, ref)
    log = SimLog()
    try:
        run_closed_loop(plant, ctrl, ref, duration=10.0, log=log)
    finally:
        log.write_parquet(out / "log.parquet", meta)     # keeps what was logged if the run failed

Sim log schema (``log.parquet``, one row per control step, plus JSON metadata under ``almpc``):

    column                 unit     meaning
    t                      s        time since reset, at the start of the step
    px..wz (13)            SI       true state (world p, v; q_WB [w,x,y,z]; body w)
    est_px..est_wz (13)    SI       state estimate the controller saw
    ref_px..ref_wz (13)    SI       flatness-planned desired state x_des(t)
    uref0..uref3           N        flatness-planned rotor thrusts u_des(t)
    cmd0..cmd3             N        rotor thrusts commanded (RotorThrusts); NaN for rate commands
    cmd_thrust, cmd_wx..wz N, rad/s collective thrust and body rates (CollectiveThrustBodyRates);
                                    NaN for thrust commands
    applied0..applied3     N        thrusts the plant applied after clipping (``info``)
    rotor0..rotor3         N        actual rotor thrusts after the motor lag (``info``)

Metadata: vehicle, reference (and its meta), scenario, controller, seed, control_dt, command line,
``completed`` (False when the loop stopped on an error, with ``error``), ``position_rmse``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from almpc import closed_loop
from almpc.control.flatness import FlatnessPlanner
from almpc.control.references import Reference
from almpc.io import atomic_path
from almpc.sim.commands import CollectiveThrustBodyRates, RotorThrusts
from almpc.systems import nominal
from almpc.systems.state import NX, STATE_NAMES
from almpc.systems.vehicles import Vehicle

CONTROL_DT = 0.01  # [s] 100 Hz, the paper's control and logging rate


# --------------------------------------------------------------------------------------------
# Plants
# --------------------------------------------------------------------------------------------
class NominalPlant:
    """The nominal rigid-body model behind the Plant interface (RK4, thrusts clipped, no noise).

    A stand-in with ``reset/step/time/true_state/info/ground_contact`` for tests and for builds
    without :mod:`almpc.sim.plant`. Only :class:`RotorThrusts` commands.
    """

    def __init__(self, vehicle: Vehicle, control_dt: float = CONTROL_DT, substeps: int = 5):
        self.vehicle = vehicle
        self.control_dt = float(control_dt)
        self.substeps = int(substeps)
        self._x = None
        self._u = np.full(4, vehicle.hover_thrust)
        self._steps = 0

    def reset(self, x0) -> np.ndarray:
        self._x = np.array(x0, dtype=float)
        self._steps = 0
        return self._x.copy()

    def step(self, command, augment=None) -> np.ndarray:
        if not isinstance(command, RotorThrusts):
            raise ValueError("NominalPlant.step: expected a RotorThrusts command")
        u = np.clip(command.thrusts, self.vehicle.thrust_min, self.vehicle.thrust_max)
        h = self.control_dt / self.substeps
        for i in range(self.substeps):
            if augment is not None:
                u = np.clip(augment(self.time + i * h, self._x.copy(), u),
                            self.vehicle.thrust_min, self.vehicle.thrust_max)
            self._x = nominal.rk4_step(self._x, u, h, self.vehicle)
        self._u = u
        self._steps += 1
        return self._x.copy()

    @property
    def time(self) -> float:
        return self._steps * self.control_dt

    @property
    def true_state(self) -> np.ndarray:
        return self._x.copy()

    @property
    def ground_contact(self) -> bool:
        return bool(self._x[2] < 0.0)

    @property
    def info(self) -> dict:
        return {"rotor_thrusts": self._u.copy(), "commanded_thrusts": self._u.copy(),
                "mass": self.vehicle.mass, "wind_W": np.zeros(3), "payload_position_W": None,
                "cable_tension": None}


def make_plant(vehicle: Vehicle, scenario: str, *, seed: int = 0, control_dt: float = CONTROL_DT):
    """The simulator's :class:`almpc.sim.Plant` for ``scenario`` (``"nominal"``: :class:`NominalPlant`)."""
    if scenario == "nominal":
        return NominalPlant(vehicle, control_dt)
    from almpc.sim import Plant, get_scenario

    return Plant(vehicle, get_scenario(scenario, seed=seed, vehicle=vehicle), control_dt=control_dt)


def scenario_names() -> tuple[str, ...]:
    from almpc.sim import SCENARIO_NAMES

    return (*SCENARIO_NAMES, "nominal")


# --------------------------------------------------------------------------------------------
# Controllers: name -> factory(vehicle, ref, options) so other registries can plug in
# --------------------------------------------------------------------------------------------
ControllerFactory = Callable[[Vehicle, Reference, dict], object]


def _geometric(vehicle: Vehicle, ref: Reference, options: dict):
    from almpc.control.geometric import GeometricController

    return GeometricController(vehicle, ref, control_dt=options.get("control_dt", CONTROL_DT))


def _geometric_rates(vehicle: Vehicle, ref: Reference, options: dict):
    from almpc.control.geometric import GeometricController

    return GeometricController(vehicle, ref, output="rates",
                               control_dt=options.get("control_dt", CONTROL_DT))


BASELINE_CONTROLLERS: dict[str, ControllerFactory] = {
    "geometric": _geometric,
    "geometric_rates": _geometric_rates,
}


def controller_factories() -> dict[str, ControllerFactory]:
    """Baselines here, plus ``almpc.control.controllers.CONTROLLERS`` (same factory signature)
    when that registry exists in this build."""
    factories = dict(BASELINE_CONTROLLERS)
    try:
        from almpc.control import controllers
    except ImportError:
        return factories
    factories.update(getattr(controllers, "CONTROLLERS", {}))
    return factories


def make_controller(name: str, vehicle: Vehicle, ref: Reference, options: dict | None = None):
    factories = controller_factories()
    if name not in factories:
        raise ValueError(f"controller: unknown name {name!r}; expected one of {sorted(factories)}")
    return factories[name](vehicle, ref, dict(options or {}))


# --------------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------------
_COLUMNS = (
    ["t"] + list(STATE_NAMES) + [f"est_{n}" for n in STATE_NAMES] + [f"ref_{n}" for n in STATE_NAMES]
    + [f"uref{i}" for i in range(4)] + [f"cmd{i}" for i in range(4)]
    + ["cmd_thrust", "cmd_wx", "cmd_wy", "cmd_wz"]
    + [f"applied{i}" for i in range(4)] + [f"rotor{i}" for i in range(4)]
)


class SimLog:
    """Rows of a closed-loop run, appended step by step (see the module docstring for columns)."""

    columns = tuple(_COLUMNS)

    def __init__(self):
        self._rows: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, t: float, x_true, x_est, x_ref, u_ref, command, info: dict) -> None:
        cmd = np.full(4, np.nan)
        rates = np.full(4, np.nan)
        if isinstance(command, RotorThrusts):
            cmd = command.thrusts
        elif isinstance(command, CollectiveThrustBodyRates):
            rates = np.concatenate([[float(command.thrust)], command.body_rates])
        self._rows.append(np.concatenate([
            [t], x_true, x_est, x_ref, u_ref, cmd, rates,
            info.get("commanded_thrusts", np.full(4, np.nan)), info.get("rotor_thrusts", np.full(4, np.nan)),
        ]))

    def array(self) -> np.ndarray:
        """``(T, len(columns))``."""
        if not self._rows:
            return np.zeros((0, len(_COLUMNS)))
        return np.vstack(self._rows)

    def column(self, name: str) -> np.ndarray:
        return self.array()[:, _COLUMNS.index(name)]

    def block(self, prefix: str) -> np.ndarray:
        """``(T, 13)`` state block: ``""`` true, ``"est_"`` estimate, ``"ref_"`` reference."""
        idx = [_COLUMNS.index(prefix + n) for n in STATE_NAMES]
        return self.array()[:, idx]

    def write_parquet(self, path: str | os.PathLike, meta: dict) -> Path:
        """Write atomically (temporary file, then rename)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        data = self.array()
        table = pa.table({name: data[:, j] for j, name in enumerate(_COLUMNS)})
        meta = {**meta, "columns": list(_COLUMNS), "rows": len(self)}
        table = table.replace_schema_metadata({"almpc": json.dumps(meta, default=_json_default)})
        path = Path(path)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        return path


def read_sim_log(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Columns and metadata of a file written by :meth:`SimLog.write_parquet`."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(b"almpc")
    if raw is None:
        raise ValueError(f"sim log {path}: no 'almpc' metadata")
    return {name: table.column(name).to_numpy() for name in table.column_names}, json.loads(raw)


def _json_default(o):
    return o.tolist() if hasattr(o, "tolist") else str(o)


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------
def initial_state(ref: Reference) -> np.ndarray:
    """Hover at the reference's start point."""
    return nominal.hover_state(ref.initial_position())


def run_closed_loop(plant, controller, ref: Reference, *, duration: float, log: SimLog,
                    vehicle: Vehicle | None = None, x0=None, augment=None,
                    progress: Callable[[int], None] | None = None, stop_on_ground: bool = True,
                    report_applied_input: bool = False) -> SimLog:
    """Fly ``controller`` on ``plant`` for ``duration`` [s] from hover at the reference's start.

    The step itself is :func:`almpc.closed_loop.fly_steps` (shared with ``almpc fly``); what is
    particular to this runner:

    - ``x0`` default: hover at ``ref.initial_position()`` (:func:`initial_state`);
    - one :class:`SimLog` row per step, appended *after* the plant step, so ``applied``/``rotor``
      are that step's ``plant.info`` and a failure midway leaves the rows so far in ``log``;
      ``ref_*``/``uref*`` from the flatness planner of ``vehicle`` (default ``plant.vehicle``);
    - ``augment`` is passed to ``plant.step``; None (default): the controller's own ``augment``
      attribute, as in ``almpc fly`` (the L1 hook of ``nominal_l1``; the geometric controllers
      have none);
    - the controller's ``observe_applied_input`` is not called unless ``report_applied_input``
      (the learned controllers then fall back to their sent input, see docs/active_learning.md;
      ``almpc fly`` reports it; kept off so ``almpc sim``/``demo`` logs stay as they were);
    - stops early (returns) when the true vehicle goes below z = 0 (``stop_on_ground``); no
      other crash check (non-finite or far-off states are logged, not stopped on).

    ``progress(steps_done)`` is called every step if given, the stopping step included.
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration: expected > 0 s, got {duration}")
    vehicle = vehicle or plant.vehicle
    planner = FlatnessPlanner(vehicle)
    x0 = initial_state(ref) if x0 is None else np.asarray(x0, dtype=float)
    steps = int(round(duration / plant.control_dt))
    x_ref_all, u_ref_all = planner.plan(ref, np.arange(steps) * plant.control_dt)

    def record(step: closed_loop.Step) -> None:
        log.append(step.t, step.x_true, step.x_est, x_ref_all[step.k], u_ref_all[step.k], step.command,
                   plant.info)
        if progress is not None:
            progress(step.k + 1)

    augment = closed_loop.CONTROLLER_AUGMENT if augment is None else augment
    closed_loop.fly_steps(plant, controller, x0, steps, augment=augment,
                          report_applied_input=report_applied_input,
                          stop=closed_loop.stop_on_ground_contact(plant) if stop_on_ground else None,
                          on_step=record)
    return log


def position_rmse(log: SimLog, *, start: float = 0.0) -> float:
    """RMSE [m] of the true position against the reference from ``start`` [s] on."""
    data_t = log.column("t")
    keep = data_t >= start
    err = log.block("")[keep, 0:3] - log.block("ref_")[keep, 0:3]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1)))) if err.size else float("nan")


def max_position_error(log: SimLog, *, start: float = 0.0) -> float:
    keep = log.column("t") >= start
    err = log.block("")[keep, 0:3] - log.block("ref_")[keep, 0:3]
    return float(np.max(np.linalg.norm(err, axis=-1))) if err.size else float("nan")


__all__ = ["NX", "CONTROL_DT", "NominalPlant", "make_plant", "scenario_names", "make_controller",
           "controller_factories", "BASELINE_CONTROLLERS", "SimLog", "read_sim_log", "run_closed_loop",
           "initial_state", "position_rmse", "max_position_error"]
