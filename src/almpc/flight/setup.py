"""One flight from names, with one set of defaults: :class:`FlightSetup` -> :func:`fly` -> record.

    record = fly(FlightSetup("adaptive", "payload", "circle"))
    record.summary()["position_rmse_m"], record.status, record.counters

:func:`build` turns a setup into ``(controller, plant, reference, ...)``; :func:`fly` flies it
through the one stepping loop (:func:`almpc.flight.loop.fly_steps`) with the estimate guard on,
records every step (:class:`~almpc.flight.record.FlightRecord`) and, with ``out``, writes the
record (``.npz``, ``.parquet``) and its plot even when the flight crashed, failed or was
interrupted. ``almpc sim``, ``demo``, ``fly``, ``experiment`` and ``collect`` all come here.

Defaults that used to differ between runners, now one choice each:
- the learned controllers' UT prior and input-delay alignment come from the scenario flown;
- the thrusts the plant applied are reported to the controller after every step;
- the flight starts in the planned state of the reference at t = 0 (hover at its start);
- a crash (:class:`~almpc.flight.loop.CrashLimits`) ends the flight.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np

from almpc.flight.faults import CONTROLLER_FAULTS, FaultyController, FaultyPlant, split_scenario
from almpc.flight.guards import EstimateGuard
from almpc.flight.loop import CrashLimits, Step, fly_steps, stop_on_crash
from almpc.flight.record import FlightRecord, RecordBuilder

PLANTS = ("sim", "rotorpy")
CONTROL_DT = 0.01  # [s] the paper's 100 Hz control and logging rate
MAX_DURATION_S = 24 * 3600.0  # one day of simulated flight: anything longer is a typo
# FlightSetup fields that are shortcuts for ActiveLearningOptions fields (the CLI's --learner ...).
_OPTION_SHORTCUTS = ("learner", "lr", "batch_size")


class FlightInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`fly`; ``record`` holds the steps flown (status ``interrupted``), already
    written to ``out`` when one was given."""

    def __init__(self, record: FlightRecord):
        super().__init__("flight interrupted")
        self.record = record


class FlightFailed(RuntimeError):
    """An exception inside the loop; ``record`` holds the steps flown (status ``failed``)."""

    def __init__(self, record: FlightRecord, error: BaseException):
        super().__init__(f"flight failed after {len(record.t)} steps: {error!r}")
        self.record, self.error = record, error


def option_fields() -> dict[str, object]:
    """ActiveLearningOptions field name -> its type annotation (as written)."""
    from almpc.control.controllers import ActiveLearningOptions

    return {f.name: f.type for f in dataclasses.fields(ActiveLearningOptions)}


def validate_options(options: Mapping, *, arg: str = "options") -> dict:
    """Check ``options`` against :class:`ActiveLearningOptions`: known keys and values of the
    field's type; returns a plain dict. Errors name ``arg``, the key and the valid keys/types."""
    if not isinstance(options, Mapping):
        raise ValueError(
            f"{arg}: expected a JSON object of ActiveLearningOptions fields, got {type(options).__name__}"
        )
    fields = option_fields()
    unknown = sorted(set(options) - set(fields))
    if unknown:
        valid = ", ".join(f"{k} ({t})" for k, t in fields.items())
        raise ValueError(f"{arg}: unknown key(s) {unknown}; valid keys (type): {valid}")
    for key, value in options.items():
        if not _fits_annotation(value, str(fields[key])):
            raise ValueError(f"{arg}: {key} expected {fields[key]}, got {value!r} ({type(value).__name__})")
    return dict(options)


def _fits_annotation(value, annotation: str) -> bool:
    """A JSON value against a field annotation written as text (``int``, ``float | None``, ...)."""
    kinds = {part.strip() for part in annotation.split("|")}
    if value is None:
        return "None" in kinds
    checks = {
        "bool": lambda v: isinstance(v, bool),
        "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "float": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
        "str": lambda v: isinstance(v, str),
        "tuple": lambda v: isinstance(v, list | tuple),
    }
    known = [checks[k] for k in kinds if k in checks]
    return any(check(value) for check in known) if known else True


@dataclasses.dataclass(frozen=True)
class FlightSetup:
    """Everything that names one flight; validated on construction (errors name the field).

    Attributes:
        controller: a name of :data:`almpc.control.controllers.CONTROLLER_NAMES`.
        scenario: a simulator scenario, ``+``-composable (``payload+wind_gust``).
        reference: a name of :data:`almpc.trajectories.REFERENCE_NAMES`.
        vehicle: ``paper250`` or ``crazyflie``.
        duration: [s] flight time, finite, in (0, 1 day].
        seed: the scenario's random streams (noise, gusts), >= 0.
        control_dt: [s] control period (100 Hz, the paper's).
        plant: ``sim`` (almpc.sim) or ``rotorpy`` (RotorPy's multirotor, almpc.plants.rotorpy).
        model_path: learned model file; None: the vehicle's shipped model.
        learner, lr, batch_size: shortcuts for those ActiveLearningOptions fields.
        altitude: [m] hover altitude (hover reference), None: the reference's default.
        options: more ActiveLearningOptions fields (validated: unknown keys are refused).
        guard_estimates: validate every estimate before the controller sees it (the guard rails
            of :mod:`almpc.flight.guards`); False: the paper's raw loop.
        limits: when the flight counts as crashed.
        plant_parameters: the vehicle the plant simulates, as
            :class:`~almpc.systems.perturbation.PlantParameters` fields (factors of the nominal
            vehicle, e.g. ``{"mass": 1.25}``; on RotorPy also ``translational_lift``, ``flapping``);
            empty: the nominal vehicle. The controller, its model and the firmware keep the nominal.
    """

    controller: str = "adaptive"
    scenario: str = "default"
    reference: str = "circle"
    vehicle: str = "paper250"
    duration: float = 20.0
    seed: int = 0
    control_dt: float = CONTROL_DT
    plant: str = "sim"
    model_path: str | None = None
    learner: str = "kalman"
    lr: float = 2e-4
    batch_size: int = 20
    altitude: float | None = None
    options: Mapping = dataclasses.field(default_factory=dict)
    guard_estimates: bool = True
    limits: CrashLimits = dataclasses.field(default_factory=CrashLimits)
    plant_parameters: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        from almpc.control.controllers import CONTROLLER_NAMES
        from almpc.sim import get_scenario
        from almpc.systems.vehicles import get_vehicle
        from almpc.trajectories import REFERENCE_NAMES

        if self.controller not in CONTROLLER_NAMES:
            raise ValueError(f"controller: expected one of {CONTROLLER_NAMES}, got {self.controller!r}")
        if self.reference not in REFERENCE_NAMES:
            raise ValueError(f"reference: expected one of {list(REFERENCE_NAMES)}, got {self.reference!r}")
        get_vehicle(self.vehicle)
        get_scenario(split_scenario(self.scenario)[0])  # raises naming the unknown part
        if self.plant not in PLANTS:
            raise ValueError(f"plant: expected one of {PLANTS}, got {self.plant!r}")
        _check_number("duration", self.duration, 0.0, MAX_DURATION_S, "s")
        _check_number("control_dt", self.control_dt, 1e-4, 1.0, "s")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if self.altitude is not None:
            _check_number("altitude", self.altitude, 0.0, 100.0, "m")
        validate_options(self._option_fields())
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))
        physical = self.physical_parameters()
        if physical.has_aero and self.plant != "rotorpy":
            raise ValueError(f"plant_parameters: translational_lift and flapping need plant 'rotorpy' "
                             f"(almpc.sim does not simulate them), got plant {self.plant!r}")
        object.__setattr__(self, "plant_parameters", MappingProxyType(physical.changed()))
        self.active_learning_options()  # the options' own checks (ranges, combinations)

    @property
    def label(self) -> str:
        """File-name label of the flight: ``<controller>_<scenario>_<reference>_s<seed>`` (characters
        other than letters, digits, ``.`` and ``_`` in the scenario become ``-``)."""
        scenario = re.sub(r"[^A-Za-z0-9_.]", "-", self.scenario)
        return f"{self.controller}_{scenario}_{self.reference}_s{self.seed}"

    def _option_fields(self) -> dict:
        return {**{k: getattr(self, k) for k in _OPTION_SHORTCUTS}, **dict(self.options)}

    def active_learning_options(self, scenario=None):
        """The :class:`ActiveLearningOptions` of this flight: the shortcuts, then ``options``; the UT
        prior and input-delay alignment from ``scenario`` unless ``options`` set them."""
        from almpc.control.controllers import ActiveLearningOptions, estimate_std_of

        fields = self._option_fields()
        if scenario is not None:
            fields = {
                "estimate_std": estimate_std_of(scenario),
                "input_delay_steps": scenario.estimate_delay_steps + scenario.command_delay_steps,
                **fields,
            }
        try:
            return ActiveLearningOptions(**fields)
        except (TypeError, ValueError) as err:
            # a shortcut field (lr, ...) that options does not override is named as itself (the CLI's --lr)
            field = str(err).partition(":")[0]
            own = field in _OPTION_SHORTCUTS and field not in self.options
            raise ValueError(str(err) if own else f"options: {err}") from None

    def physical_parameters(self):
        """The :class:`~almpc.systems.perturbation.PlantParameters` of ``plant_parameters``."""
        from almpc.systems.perturbation import PlantParameters

        return PlantParameters.from_dict(self.plant_parameters, arg="plant_parameters")

    def as_dict(self) -> dict:
        """JSON-able fields (``limits`` as a dict; ``plant_parameters`` only when not nominal, so
        the setups of nominal flights read as before the field existed)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["options"] = dict(self.options)
        d["limits"] = dataclasses.asdict(self.limits)
        if self.plant_parameters:
            d["plant_parameters"] = dict(self.plant_parameters)
        else:
            del d["plant_parameters"]
        return d


def _check_number(field: str, value, lo: float, hi: float, unit: str) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float | np.floating)
        or not math.isfinite(value)
        or not lo < value <= hi
    ):
        raise ValueError(f"{field}: expected a finite number in ({lo:g}, {hi:g}] {unit}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Flight:
    """What :func:`build` makes of a setup."""

    setup: FlightSetup
    vehicle: object
    scenario: object
    reference: object
    controller: object
    plant: object
    model: object | None
    model_meta: dict
    guard: EstimateGuard | None = None  # the estimate guard (None: the paper's raw loop)


def load_learned_model(vehicle, model_path: str | None):
    """The discrete model at ``model_path`` or the vehicle's shipped one (:func:`build` checks that
    it fits the flight: vehicle, input kind, step)."""
    if model_path is None:
        from almpc.models import shipped_model

        return shipped_model(vehicle.name, "discrete")
    from almpc.models.files import load_model

    return load_model(model_path, kind="discrete")


def model_file_digest(vehicle, model_path: str | None) -> str:
    """SHA-256 of the model file a learned flight of ``vehicle`` uses (``model_path`` or the shipped
    one): flights kept by experiments are reused only with the same model bytes."""
    import hashlib

    from almpc.models import shipped_model_path

    path = Path(model_path) if model_path is not None else shipped_model_path(vehicle.name, "discrete")
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _is_file_model(model, vehicle, model_path: str | None) -> bool:
    """Whether an in-memory ``model`` is the one in its setup's file (``model_path`` or the shipped
    one; experiments load it once and pass it to every flight): same weights of every layer."""
    try:
        on_file = load_learned_model(vehicle, model_path)
    except (OSError, ValueError):
        return False
    try:
        layers = [(model.weights, on_file.weights), (model.biases, on_file.biases)]
        if any(len(mine) != len(theirs) for mine, theirs in layers):
            return False
        pairs = [pair for mine, theirs in layers for pair in zip(mine, theirs, strict=True)]
        pairs += [(getattr(model, k), getattr(on_file, k))
                  for k in ("input_mean", "input_std", "output_mean", "output_std")]
    except AttributeError:  # not a DiscreteTimeMLP
        return False
    return all(np.array_equal(a, b) for a, b in pairs)


def offline_one_step_rmse(vehicle, model_path: str | None) -> tuple[float, float, float] | None:
    """``(v [m/s], attitude [rad], w [rad/s])``: the model file's one-step RMSEs on its validation
    flights (``provenance.metrics.val_one_step``), or None when the file does not hold them."""
    from almpc.models import shipped_model_path
    from almpc.models.files import read_header

    path = Path(model_path) if model_path is not None else shipped_model_path(vehicle.name, "discrete")
    metrics = read_header(path).get("provenance", {}).get("metrics", {}).get("val_one_step", {})
    try:
        values = (float(metrics["v_rmse"]), math.radians(float(metrics["attitude_rmse_deg"])),
                  float(metrics["w_rmse"]))
    except (KeyError, TypeError, ValueError):
        return None
    return values if all(math.isfinite(v) and v > 0 for v in values) else None


def make_plant(kind: str, vehicle, scenario, control_dt: float, physical=None):
    """A plant of the :class:`almpc.systems.plant.Plant` protocol: ``sim`` or ``rotorpy``;
    ``physical``: the simulated vehicle (:class:`~almpc.systems.perturbation.PlantParameters`)."""
    if kind == "sim":
        from almpc.sim import Plant

        return Plant(vehicle, scenario, control_dt=control_dt, physical=physical)
    if kind == "rotorpy":
        from almpc.plants.rotorpy import RotorPyPlant

        try:
            return RotorPyPlant(vehicle, scenario, control_dt=control_dt, physical=physical)
        except ImportError as err:  # RotorPy itself is optional (pip install 'almpc[rotorpy]')
            raise ValueError(f"plant: 'rotorpy' needs RotorPy: {err}") from None
    raise ValueError(f"plant: expected one of {PLANTS}, got {kind!r}")


def build(setup: FlightSetup, model=None, *, reference=None) -> Flight:
    """Vehicle, scenario, reference, controller and plant of ``setup`` (``model`` overrides the file,
    ``reference`` a :class:`~almpc.trajectories.Reference` the name cannot express, e.g. a
    collection flight's plane and speed)."""
    from almpc.control.controllers import CONTROLLER_SPECS, make_controller
    from almpc.flight.faults import split_scenario
    from almpc.sim import get_scenario
    from almpc.systems.vehicles import get_vehicle
    from almpc.trajectories import get_reference

    vehicle = get_vehicle(setup.vehicle)
    disturbances, faults = split_scenario(setup.scenario)
    scenario = get_scenario(disturbances, seed=setup.seed, vehicle=vehicle)
    ref_options = {} if setup.altitude is None else {"altitude": setup.altitude}
    ref = (
        reference
        if reference is not None
        else get_reference(setup.reference, vehicle=vehicle, **ref_options)
    )
    spec = CONTROLLER_SPECS[setup.controller]
    model_meta = {}
    if spec.learned:
        from almpc.models.files import check_model_fits

        in_file = model is None  # else the caller's in-memory model: no file to name
        if model is None:
            model = load_learned_model(vehicle, setup.model_path)
        # the vehicle, the input the MPC sends (rotor thrusts [N]) and the step against the flight's
        source = f"model file {setup.model_path}" if setup.model_path else f"the shipped {vehicle.name} model"
        check_model_fits(model, vehicle, control_dt=setup.control_dt, source=source)
        model_meta = {"path": setup.model_path or "shipped", "dt": float(model.dt),
                      "sha256": model_file_digest(vehicle, setup.model_path) if in_file else None}
    options = setup.active_learning_options(scenario)
    if spec.learned and options.learner == "kalman" and options.kalman_noise_std is None and (
            in_file or _is_file_model(model, vehicle, setup.model_path)):
        # the Kalman learner's measurement noise: what the offline model leaves unexplained
        options = options.replace(kalman_noise_std=offline_one_step_rmse(vehicle, setup.model_path))
    controller = make_controller(
        setup.controller,
        vehicle,
        ref,
        model=model if spec.learned else None,
        options=options,
        control_dt=setup.control_dt,
    )
    plant = make_plant(setup.plant, vehicle, scenario, setup.control_dt,
                       physical=setup.physical_parameters() if setup.plant_parameters else None)
    if any(f.name not in CONTROLLER_FAULTS for f in faults):
        plant = FaultyPlant(plant, faults, seed=setup.seed)
    if any(f.name in CONTROLLER_FAULTS for f in faults):
        controller = FaultyController(controller, faults, control_dt=setup.control_dt, seed=setup.seed)
    guard = EstimateGuard(vehicle, setup.control_dt) if setup.guard_estimates else None
    return Flight(
        setup, vehicle, scenario, ref, controller, plant, model if spec.learned else None, model_meta, guard
    )


def initial_state(vehicle, ref) -> np.ndarray:
    """The reference's planned state at ``t = 0`` (hover at its start point)."""
    from almpc.trajectories import FlatnessPlanner

    x_des, _ = FlatnessPlanner(vehicle).plan(ref, np.array([0.0]))
    return x_des[0]


OUTPUT_FORMATS = ("npz", "parquet", "png")


def fly(
    setup: FlightSetup,
    *,
    model=None,
    out: str | Path | None = None,
    formats=OUTPUT_FORMATS,
    x0=None,
    progress: Callable[[int, int], None] | None = None,
    command_line: str = "",
    flight: Flight | None = None,
    on_step: Callable[[Step], None] | None = None,
    keep_steps: bool = True,
) -> FlightRecord:
    """Fly ``setup``; returns its :class:`FlightRecord` (status completed or crashed).

    With ``out`` (a path without suffix, e.g. ``runs/demo/flight``) the record is written as
    ``out.npz`` / ``out.parquet`` and plotted to ``out.png`` (``formats``), whatever the outcome.
    Ctrl-C raises :class:`FlightInterrupted` and any other exception :class:`FlightFailed`, each
    carrying the partial record (already written). ``flight``: a pre-built :func:`build` result.
    ``on_step``: a sink of every :class:`~almpc.flight.loop.Step` besides the record's;
    ``keep_steps=False``: the record keeps no per-step rows (status, counters and meta only), for
    long flights whose sink keeps what it needs (the soak).
    """
    flight = flight or build(setup, model)
    plant, controller, ref, vehicle = flight.plant, flight.controller, flight.reference, flight.vehicle
    steps = int(round(setup.duration / setup.control_dt))
    from almpc.trajectories import FlatnessPlanner

    x_des, u_des = FlatnessPlanner(vehicle).plan(ref, np.arange(steps) * setup.control_dt)
    x0 = x_des[0].copy() if x0 is None else np.asarray(x0, float)
    builder = RecordBuilder(x_des, u_des)
    guard = flight.guard

    def sink(step: Step) -> None:
        if keep_steps:
            builder.append(step, controller)
        if on_step is not None:
            on_step(step)
    status, reason, stop_time, error, raised = "completed", "", None, "", None
    start = time.perf_counter()
    try:
        outcome = fly_steps(
            plant,
            controller,
            x0,
            steps,
            guard=guard,
            augment=getattr(controller, "augment", None),
            stop=stop_on_crash(plant, x_des, setup.limits),
            on_step=sink,
            progress=progress,
        )
        if outcome.stop_reason:
            status, reason, stop_time = "crashed", outcome.stop_reason, outcome.stop_time
    except KeyboardInterrupt as err:
        status, raised = "interrupted", err
    except Exception as err:  # kept in the record, re-raised as FlightFailed
        status, error, raised = "failed", repr(err), err
    record = builder.finish(
        status=status,
        controller=setup.controller,
        scenario=setup.scenario,
        reference=setup.reference,
        control_dt=setup.control_dt,
        crash_reason=reason,
        crash_time_s=stop_time,
        error=error,
        counters=flight_counters(guard, controller, plant),
        learner_finite=learner_finite(controller),
        meta=_meta(setup, flight, command_line, time.perf_counter() - start),
    )
    if out is not None:
        write_record(record, out, formats)
    if status == "interrupted":
        raise FlightInterrupted(record) from raised
    if status == "failed":
        raise FlightFailed(record, raised) from raised
    return record


def write_record(record: FlightRecord, out: str | Path, formats=OUTPUT_FORMATS) -> list[Path]:
    """Write ``record`` as ``out.<format>`` for each of ``formats`` (plot last: a failing plot
    cannot cost the data). The format is appended, never swapped for a suffix: a label with a dot
    (``..._rotor_loss-t-4-factor-0.6_hover_s0``) keeps its whole name."""
    from almpc.flight import plots

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    if "npz" in formats:
        written.append(record.to_npz(out.with_name(f"{out.name}.npz")))
    if "parquet" in formats:
        written.append(record.to_parquet(out.with_name(f"{out.name}.parquet")))
    if "png" in formats:
        written.append(plots.plot_flight(record, out.with_name(f"{out.name}.png")))
    return written


def flight_counters(guard, controller, plant) -> dict:
    """The record's counters: the estimate guard's, the injected faults, the controller's own."""
    counters = dict(guard.counters) if guard is not None else {}
    injected = getattr(plant, "injected", 0) + getattr(controller, "injected", 0)
    if hasattr(plant, "injected") or hasattr(controller, "injected"):
        counters["faults_injected"] = int(injected)
    counters.update({str(k): int(v) for k, v in (getattr(controller, "counters", None) or {}).items()})
    return counters


def learner_finite(controller) -> bool | None:
    """Whether the online learner's last layer is finite (None without one)."""
    learner = getattr(controller, "learner", None)
    if learner is None or not getattr(controller, "online_learning", False):
        return None
    W, b = learner.last_layer
    return bool(np.all(np.isfinite(W)) and np.all(np.isfinite(b)))


def _meta(setup: FlightSetup, flight: Flight, command_line: str, wall_s: float) -> dict:
    from almpc import __version__

    return {
        **setup.as_dict(),
        "model": flight.model_meta,
        "almpc_version": __version__,
        "command": command_line,
        "wall_s": wall_s,
    }


__all__ = [
    "PLANTS",
    "Flight",
    "FlightFailed",
    "FlightInterrupted",
    "FlightSetup",
    "build",
    "fly",
    "initial_state",
    "load_learned_model",
    "make_plant",
    "option_fields",
    "validate_options",
    "write_record",
]
