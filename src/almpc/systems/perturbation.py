"""The physical vehicle a plant simulates, as factors of the nominal one; seeded random draws of it.

The firmware, the nominal model and every controller keep the *nominal* :class:`Vehicle`; a plant
built with a :class:`PlantParameters` simulates a vehicle whose mass, inertia, motor coefficients,
motor time constant and drag are the nominal ones times the given factors (and, on RotorPy, with
its aerodynamic effects that almpc.sim does not model). Domain-randomised data collection
(``almpc collect --randomise``) draws one per flight with :func:`draw_parameters`.

    params = PlantParameters(mass=1.25, body_drag=2.0)
    true_vehicle = params.apply(PAPER_QUADROTOR)        # what the plant flies
    ranges = ParameterRanges.default()
    params = draw_parameters(ranges, np.random.default_rng([0, 3, RANDOMISE_STREAM]))

Default ranges (:meth:`ParameterRanges.default`; relative half-widths, uniform draws; why):

=====================  ==========  ======================================================================
field                  half-width  why
=====================  ==========  ======================================================================
mass                   0.20        +-20 %: batteries, cameras and markers change a 250 g vehicle by 30-60 g
inertia (each axis)    0.20        +-20 %, independent per axis: the frame's inertia is estimated
thrust_coefficient     0.10        +-10 %: propeller batches, wear and battery voltage (static-thrust tests)
torque_coefficient     0.20        +-20 %: the yaw-torque ratio is the least known motor constant
motor_time_constant    0.30        +-30 %: 20-40 ms for motors of this class (vehicles.py)
rotor_drag             0.50        +-50 %: k_d, k_z from the literature's 0.3-0.5 1/s band, not identified
body_drag              0.50        +-50 %: C_d A of the frame is a guess (vehicles.py)
=====================  ==========  ======================================================================

The RotorPy-only effects (``translational_lift`` k_h [N/(m/s)^2 per rotor] and ``flapping``
k_flap [N m/((rad/s)(m/s))]) are absolute coefficients (nominal 0), drawn uniformly in
``[0, max]``; their default maximum is 0 (almpc.sim cannot simulate them, and they are the effects
kept for testing on a plant the training never saw).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from almpc.systems.vehicles import GRAVITY, Vehicle

RANDOMISE_STREAM = 7  # SeedSequence stream of the per-flight draws (plant noise uses streams 0, 1)
FACTOR_FIELDS = ("mass", "inertia", "thrust_coefficient", "torque_coefficient", "motor_time_constant",
                 "rotor_drag", "body_drag")
AERO_FIELDS = ("translational_lift", "flapping")
MAX_RELATIVE_RANGE = 0.9  # a factor must stay > 0: half-widths in [0, 0.9]
MAX_FACTOR = 10.0
# Upper bounds accepted for the RotorPy effects: 10x RotorPy's Hummingbird k_h (3.39e-3 kg/m) and a
# flapping moment of 0.1 N m per rotor at 1000 rad/s and 10 m/s: anything above is a typo.
MAX_AERO = {"translational_lift": 3.39e-2, "flapping": 1e-5}


@dataclasses.dataclass(frozen=True)
class PlantParameters:
    """The physical vehicle of a plant as factors of the nominal one (1.0: nominal).

    Attributes:
        mass: take-off mass factor.
        inertia: ``(3,)`` factors of the principal moments (x, y, z).
        thrust_coefficient: factor of ``k_eta`` (thrust per rotor speed squared) of every rotor.
        torque_coefficient: factor of the yaw torque per newton of thrust (``kappa``).
        motor_time_constant: factor of the rotor-speed lag.
        rotor_drag: factor of the rotor drag ``k_d`` and the induced inflow ``k_z``.
        body_drag: factor of the parasitic drag coefficients (all axes).
        translational_lift: RotorPy's ``k_h`` [N/(m/s)^2] per rotor (0: off; almpc.sim refuses > 0).
        flapping: RotorPy's ``k_flap`` [N m/((rad/s)(m/s))] per rotor (0: off; almpc.sim refuses > 0).
    """

    mass: float = 1.0
    inertia: tuple = (1.0, 1.0, 1.0)
    thrust_coefficient: float = 1.0
    torque_coefficient: float = 1.0
    motor_time_constant: float = 1.0
    rotor_drag: float = 1.0
    body_drag: float = 1.0
    translational_lift: float = 0.0
    flapping: float = 0.0

    def __post_init__(self):
        inertia = np.asarray(self.inertia, dtype=float).ravel()
        if inertia.size == 1:  # one factor for every axis
            inertia = np.repeat(inertia, 3)
        if inertia.shape != (3,):
            raise ValueError(f"PlantParameters.inertia: expected 1 or 3 factors, got {self.inertia!r}")
        object.__setattr__(self, "inertia", tuple(float(v) for v in inertia))
        for name in FACTOR_FIELDS:
            values = getattr(self, name) if name == "inertia" else (getattr(self, name),)
            if not all(_number(v) and 0.0 < v <= MAX_FACTOR for v in values):
                raise ValueError(f"PlantParameters.{name}: expected factors in (0, {MAX_FACTOR:g}] of the "
                                 f"nominal vehicle's, got {getattr(self, name)!r}")
            if name != "inertia":
                object.__setattr__(self, name, float(getattr(self, name)))
        _freeze_in_range(self, AERO_FIELDS, MAX_AERO, "PlantParameters.", "a coefficient")

    @classmethod
    def from_dict(cls, values, *, arg: str = "plant_parameters") -> PlantParameters:
        """From a mapping of field -> value; errors name ``arg`` and the valid fields."""
        if isinstance(values, PlantParameters):
            return values
        if not hasattr(values, "items"):
            raise ValueError(f"{arg}: expected a mapping of PlantParameters fields, got {values!r}")
        known = FACTOR_FIELDS + AERO_FIELDS
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"{arg}: unknown field(s) {unknown}; expected some of {list(known)}")
        try:
            return cls(**dict(values))
        except ValueError as err:
            raise ValueError(f"{arg}: {err}") from None

    @classmethod
    def parse(cls, text: str, *, arg: str = "--plant-params") -> PlantParameters:
        """``"mass=1.25,inertia=0.8,body_drag=2"`` (``inertia=0.9:1.0:1.1`` per axis; unnamed
        fields nominal); errors name ``arg``, the field and the expected value."""
        values: dict = {}
        for name, number in _assignments(text, arg):
            numbers = _numbers(arg, name, number, several=True)
            if len(numbers) != 1 and name != "inertia":
                raise ValueError(f"{arg}: {name} expected one number, got {number.strip()!r}")
            values[name] = tuple(numbers) if name == "inertia" else numbers[0]
        return cls.from_dict(values, arg=arg)

    @property
    def is_nominal(self) -> bool:
        return self == PlantParameters()

    @property
    def has_aero(self) -> bool:
        """Whether an effect only RotorPy simulates is on."""
        return self.translational_lift > 0.0 or self.flapping > 0.0

    def as_dict(self) -> dict:
        """JSON-able fields (``inertia`` as a list)."""
        d = dataclasses.asdict(self)
        d["inertia"] = list(self.inertia)
        return d

    def changed(self) -> dict:
        """The fields that differ from nominal (JSON-able), e.g. ``{"mass": 1.25}``."""
        nominal = PlantParameters().as_dict()
        return {k: v for k, v in self.as_dict().items() if v != nominal[k]}

    def apply(self, vehicle: Vehicle) -> Vehicle:
        """The physical vehicle: ``vehicle`` with these factors applied (validated; the thrust
        bounds stay the nominal ones, so a heavier vehicle has less margin). Nominal factors give
        ``vehicle`` itself."""
        if self.is_nominal or (self.changed().keys() <= set(AERO_FIELDS)):
            return vehicle
        if 4 * vehicle.thrust_max * self.thrust_coefficient <= vehicle.mass * self.mass * GRAVITY:
            raise ValueError(f"PlantParameters: mass x{self.mass:g} with thrust coefficient "
                             f"x{self.thrust_coefficient:g} cannot hover ({vehicle.name}: thrust_max "
                             f"{vehicle.thrust_max} N per rotor)")
        return vehicle.replace(
            mass=vehicle.mass * self.mass,
            inertia=np.asarray(vehicle.inertia) * np.asarray(self.inertia),
            thrust_coefficient=vehicle.thrust_coefficient * self.thrust_coefficient,
            yaw_torque_per_thrust=vehicle.yaw_torque_per_thrust * self.torque_coefficient,
            motor_time_constant=vehicle.motor_time_constant * self.motor_time_constant,
            rotor_drag_coefficient=vehicle.rotor_drag_coefficient * self.rotor_drag,
            induced_inflow_coefficient=vehicle.induced_inflow_coefficient * self.rotor_drag,
            body_drag_coefficients=np.asarray(vehicle.body_drag_coefficients) * self.body_drag,
        )


def _number(v) -> bool:
    number = isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool)
    return number and math.isfinite(v)


def _freeze_in_range(obj, names: tuple, high: dict, where: str, expected: str, note: str = "") -> None:
    """Each field ``name`` of ``names`` of the frozen dataclass ``obj`` checked to be a finite number
    in ``[0, high[name]]`` and stored as a float; else a ValueError
    ``"<where><name>: expected <expected> in [0, <high>]<note>, got <value>"``."""
    for name in names:
        value = getattr(obj, name)
        if not (_number(value) and 0.0 <= value <= high[name]):
            raise ValueError(f"{where}{name}: expected {expected} in [0, {high[name]:g}]{note}, "
                             f"got {value!r}")
        object.__setattr__(obj, name, float(value))


def _assignments(text: str, arg: str, *, default_ok: bool = False):
    """The ``(FIELD, VALUE text)`` items of a comma list ``"FIELD=VALUE,..."`` (blank items skipped;
    an item ``default`` as ``("default", None)`` when ``default_ok``); an item without ``=`` or with
    an unknown FIELD is a ValueError naming ``arg`` and the fields."""
    fields = list(FACTOR_FIELDS + AERO_FIELDS)
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        if default_ok and part == "default":
            yield part, None
            continue
        name, sep, number = part.partition("=")
        name = name.strip()
        if not sep or name not in fields:
            form = "'default' or FIELD=VALUE" if default_ok else "FIELD=VALUE"
            raise ValueError(f"{arg}: expected {form} with FIELD one of {fields}, got {part!r}")
        yield name, number


def _numbers(arg: str, name: str, text: str, *, several: bool) -> list[float]:
    """The number of ``text`` (``several``: its ``:``-separated numbers); a ValueError names ``arg``."""
    try:
        return [float(x) for x in (text.split(":") if several else [text])]
    except ValueError:
        raise ValueError(f"{arg}: {name} expected a number, got {text.strip()!r}") from None


@dataclasses.dataclass(frozen=True)
class ParameterRanges:
    """Ranges of :func:`draw_parameters`: relative half-widths ``r`` (factor ~ U[1 - r, 1 + r]) of
    the factor fields and maxima (coefficient ~ U[0, max]) of the RotorPy-only effects. All zero:
    every draw is nominal. Defaults and why: the module docstring (:meth:`default`)."""

    mass: float = 0.0
    inertia: float = 0.0
    thrust_coefficient: float = 0.0
    torque_coefficient: float = 0.0
    motor_time_constant: float = 0.0
    rotor_drag: float = 0.0
    body_drag: float = 0.0
    translational_lift: float = 0.0
    flapping: float = 0.0

    def __post_init__(self):
        _freeze_in_range(self, FACTOR_FIELDS, dict.fromkeys(FACTOR_FIELDS, MAX_RELATIVE_RANGE),
                         "randomisation range ", "a relative half-width", " (e.g. 0.2 for +-20 %)")
        _freeze_in_range(self, AERO_FIELDS, MAX_AERO, "randomisation range ", "a maximum coefficient")

    @classmethod
    def default(cls) -> ParameterRanges:
        """The documented default ranges (module docstring)."""
        return cls(mass=0.2, inertia=0.2, thrust_coefficient=0.1, torque_coefficient=0.2,
                   motor_time_constant=0.3, rotor_drag=0.5, body_drag=0.5)

    @classmethod
    def parse(cls, text: str, *, arg: str = "--randomise-ranges") -> ParameterRanges:
        """``"default"`` or ``"mass=0.2,inertia=0.1"`` (unnamed fields: 0; ``default,mass=0.3``:
        the defaults with changes); errors name ``arg``, the field and the expected range."""
        values: dict = {}
        for name, number in _assignments(text, arg, default_ok=True):
            if name == "default":
                values.update(dataclasses.asdict(cls.default()))
            else:
                values[name] = _numbers(arg, name, number, several=False)[0]
        try:
            return cls(**values)
        except ValueError as err:
            raise ValueError(f"{arg}: {err}") from None

    @property
    def has_aero(self) -> bool:
        return self.translational_lift > 0.0 or self.flapping > 0.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def draw_parameters(ranges: ParameterRanges, rng: np.random.Generator) -> PlantParameters:
    """One :class:`PlantParameters` from ``ranges``: each factor uniform in ``[1 - r, 1 + r]``
    (three independent inertia factors), each RotorPy effect uniform in ``[0, max]``. The same
    number of draws (11) whatever the ranges, so a flight's draw does not depend on which ranges
    are zero; a zero range gives exactly 1.0 (or 0.0)."""
    u = rng.uniform(-1.0, 1.0, size=9)
    a = rng.uniform(0.0, 1.0, size=2)

    def factor(r: float, x: float) -> float:
        return 1.0 + r * x if r > 0.0 else 1.0

    return PlantParameters(
        mass=factor(ranges.mass, u[0]),
        inertia=tuple(factor(ranges.inertia, x) for x in u[1:4]),
        thrust_coefficient=factor(ranges.thrust_coefficient, u[4]),
        torque_coefficient=factor(ranges.torque_coefficient, u[5]),
        motor_time_constant=factor(ranges.motor_time_constant, u[6]),
        rotor_drag=factor(ranges.rotor_drag, u[7]),
        body_drag=factor(ranges.body_drag, u[8]),
        translational_lift=ranges.translational_lift * a[0],
        flapping=ranges.flapping * a[1],
    )


def flight_rng(seed: int, flight: int) -> np.random.Generator:
    """The generator of collection flight ``flight`` of a run with ``seed`` (a stream of its own,
    independent of the plant's noise streams)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(flight), RANDOMISE_STREAM]))
