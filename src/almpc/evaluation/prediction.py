"""One-step predictors: a common face for every model the prediction evaluation compares.

A :class:`Predictor` maps a batch of states and inputs at the data step to the next states:

    step(x (M, 13), u (M, 4)) -> x_next (M, 13)        over ``dt`` seconds

and says which inputs it wants from a flight (``inputs(flight) -> (T, 4)``): the learned models
take the logged inputs as they are (thrust [N] or PWM, whatever they were trained on); the
physics model needs rotor thrusts [N], so for PWM logs it converts them with the vehicle's PWM
map. Four adapters:

* :class:`DiscreteModelPredictor`: the learned discrete-time model (``DiscreteTimeMLP.step``);
* :class:`HistoryModelPredictor`: a learned model that reads the logged history before each window
  (the LSTM baseline; the residual physics baseline is a :class:`DiscreteModelPredictor`);
* :class:`ContinuousModelPredictor`: a learned continuous-time model ``x' = f(x, u)``
  discretised with RK4 (the paper's continuous-time baseline, Sec. VI-A);
* :class:`PhysicsPredictor`: the nominal rigid-body model (:func:`almpc.systems.nominal.rk4_step`);
* :class:`IdentifiedPhysicsPredictor`: the rigid body with parameters identified on training
  flights (:mod:`almpc.learning.identification`: thrust map, lag, drag, yaw and inertia scale);
* :class:`ConstantVelocityPredictor`: ``v`` and ``w`` held, ``p`` and ``q`` integrated exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from almpc.data.flightlog import FlightLog
from almpc.geometry import quaternion as qt
from almpc.systems.nominal import rk4_step
from almpc.systems.state import NU, NX, P, Q, V, W
from almpc.systems.vehicles import Vehicle


@runtime_checkable
class Predictor(Protocol):
    """What the rollout harness needs from a model.

    Attributes:
        name: label used in tables and JSON.
        dt: the step ``step`` advances [s]; ``None`` if the predictor adopts the data's step
            (physics, constant velocity) via :meth:`at_dt`.
    """

    name: str
    dt: float | None

    def inputs(self, flight: FlightLog) -> np.ndarray:
        """The inputs ``(T, 4)`` this predictor wants for ``flight`` (raises ValueError if unusable)."""
        ...

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(M, 13), (M, 4) -> (M, 13)``: the state ``dt`` seconds later."""
        ...


def _check_batch(x, u) -> tuple[np.ndarray, np.ndarray]:
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.ndim != 2 or x.shape[1] != NX or u.shape != (x.shape[0], NU):
        raise ValueError(f"step: expected x (M, {NX}) and u (M, {NU}), got {x.shape} and {u.shape}")
    return x, u


def _logged_inputs(flight: FlightLog, input_kind: str, name: str) -> np.ndarray:
    if flight.input_kind != input_kind:
        raise ValueError(f"{name}: the model takes {input_kind!r} inputs but flight "
                         f"{flight.name!r} logs {flight.input_kind!r}")
    return flight.u


# --- learned models -----------------------------------------------------------------------------
class _LearnedModelPredictor:
    """What the two learned predictors share: the model's step and the inputs it was trained on."""

    @property
    def dt(self) -> float:
        return float(self.model.dt)

    def _require(self, *attrs: str) -> None:
        """A ValueError naming this predictor and the first of ``attrs`` its ``model`` lacks."""
        for attr in attrs:
            if not hasattr(self.model, attr):
                raise ValueError(f"{type(self).__name__}.model: expected an object with {attr!r}, "
                                 f"got {type(self.model).__name__}")

    def inputs(self, flight: FlightLog) -> np.ndarray:
        """The logged inputs; for a thrust-input model with an ``input_map`` on a PWM log, the thrusts
        of that map (the ones it was trained on: :mod:`almpc.models.input_map`)."""
        imap = getattr(self.model, "input_map", None)
        if imap is not None and flight.input_kind == "pwm":
            from almpc.data.preprocess import segment_ranges

            return imap.thrusts(flight, segment_ranges(flight))
        return _logged_inputs(flight, self.model.input_kind, self.name)


@dataclasses.dataclass(frozen=True, eq=False)
class DiscreteModelPredictor(_LearnedModelPredictor):
    """The learned discrete-time model ``x_{t+1} = h(x_t, u_t)`` (``DiscreteTimeMLP`` or alike).

    ``model`` needs ``step(x, u)``, ``dt`` [s] and ``input_kind``.
    """

    model: object
    name: str = "discrete"

    def __post_init__(self):
        self._require("step", "dt", "input_kind")

    def step(self, x, u) -> np.ndarray:
        x, u = _check_batch(x, u)
        return np.asarray(self.model.step(x, u), float)


@dataclasses.dataclass(frozen=True, eq=False)
class ContinuousModelPredictor(_LearnedModelPredictor):
    """A learned continuous-time model, discretised with classical RK4 (the paper's baseline).

    ``model`` needs ``dt`` [s] (the data step it was trained at), ``input_kind`` and
    ``step(x, u)`` (``ContinuousTimeMLP.step``: one RK4 step over ``dt``, the discretisation
    the MPC would use) and/or ``derivative(x, u) -> x_dot (M, 13)``. With ``substeps > 1`` (or no
    ``step``) the RK4 integration is done here over ``derivative`` and the quaternion is
    renormalised after the step.
    """

    model: object
    name: str = "continuous"
    substeps: int = 1

    def __post_init__(self):
        if not (hasattr(self.model, "derivative") or hasattr(self.model, "step")):
            raise ValueError("ContinuousModelPredictor.model: expected an object with 'derivative' "
                             f"or 'step', got {type(self.model).__name__}")
        self._require("dt", "input_kind")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError("ContinuousModelPredictor.substeps: expected an integer >= 1, "
                             f"got {self.substeps}")

    def step(self, x, u) -> np.ndarray:
        x, u = _check_batch(x, u)
        if hasattr(self.model, "step") and (self.substeps == 1 or not hasattr(self.model, "derivative")):
            return np.asarray(self.model.step(x, u), float)
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            x = rk4(self.model.derivative, x, u, h)
        return _normalised(x)


@dataclasses.dataclass(frozen=True, eq=False)
class HistoryModelPredictor(_LearnedModelPredictor):
    """A learned model that reads the logged history before each window (the LSTM baseline).

    ``model`` needs ``rollout_windows(x (T, 13), u (T, 4), starts (n,), n_steps, step_every) -> (n, n_steps+1,
    13)``, ``dt`` [s] and ``input_kind``; the rollout harness (:func:`almpc.evaluation.rollout.rollout`)
    calls :meth:`rollout_windows` instead of stepping, so the model sees the rows before every start
    (:meth:`almpc.models.lstm.LSTMDynamics.rollout_windows`). It has no memoryless one-step ``step``.
    """

    model: object
    name: str = "lstm"

    def __post_init__(self):
        self._require("rollout_windows", "dt", "input_kind")

    def rollout_windows(self, x, u, starts, n_steps: int, step_every: int = 1) -> np.ndarray:
        return self.model.rollout_windows(x, u, starts, n_steps, step_every)

    def step(self, x, u) -> np.ndarray:
        raise ValueError(f"{self.name}: a history model has no memoryless step; use rollout_windows "
                         f"(the rollout harness does)")


# the predictor of a learned model, by its model file's kind (almpc.models.files.KINDS)
PREDICTOR_OF_KIND = {"discrete": DiscreteModelPredictor, "residual_physics": DiscreteModelPredictor,
                     "continuous": ContinuousModelPredictor, "lstm": HistoryModelPredictor,
                     "history_mlp": HistoryModelPredictor}


def learned_predictor(model, kind: str, name: str):
    """The evaluation's predictor of a learned ``model`` of file kind ``kind`` (:data:`PREDICTOR_OF_KIND`)."""
    if kind not in PREDICTOR_OF_KIND:
        raise ValueError(f"kind: expected one of {tuple(PREDICTOR_OF_KIND)}, got {kind!r}")
    return PREDICTOR_OF_KIND[kind](model, name=name)


# --- model-free references ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class PhysicsPredictor:
    """The nominal rigid-body model (no drag, no motor lag) integrated with RK4.

    For PWM logs the rotor thrusts are ``vehicle.pwm_map.thrust(pwm)``; with
    ``battery_compensation`` they are scaled by ``vbat / v_ref`` using the flight's battery
    voltage ``flight.extras["vbat"]`` (``(T,)`` [V]); flights without a usable (finite) trace
    fall back to no scaling.

    Attributes:
        vehicle: parameters (mass, inertia, allocation, PWM map).
        dt: integration step [s]; ``None`` adopts the data's step (see :meth:`at_dt`).
        substeps: RK4 steps per ``dt``.
        battery_compensation: scale PWM thrust with the battery voltage.
    """

    vehicle: Vehicle
    dt: float | None = None
    substeps: int = 1
    battery_compensation: bool = False
    name: str = "physics"

    def __post_init__(self):
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f"PhysicsPredictor.dt: expected > 0 s or None, got {self.dt}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"PhysicsPredictor.substeps: expected an integer >= 1, got {self.substeps}")

    def at_dt(self, dt: float) -> PhysicsPredictor:
        return dataclasses.replace(self, dt=float(dt))

    def inputs(self, flight: FlightLog) -> np.ndarray:
        if flight.input_kind == "thrust":
            return flight.u
        if self.vehicle.pwm_map is None:
            raise ValueError(f"{self.name}: flight {flight.name!r} logs PWM but vehicle "
                             f"{self.vehicle.name!r} has no pwm_map")
        vbat = _battery_voltage(flight) if self.battery_compensation else None
        if vbat is not None:
            vbat = np.asarray(vbat, float)
            if vbat.shape != (flight.t.size,) or not np.all(np.isfinite(vbat)):
                vbat = None  # unusable voltage trace: uncompensated map (documented above)
            else:
                vbat = vbat[:, None]
        return self.vehicle.pwm_map.thrust(flight.u, vbat)

    def step(self, x, u) -> np.ndarray:
        x, u = _check_batch(x, u)
        if self.dt is None:
            raise ValueError(f"{self.name}: dt not set; call at_dt(data_dt) first")
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            x = rk4_step(x, u, h, self.vehicle)
        return _normalised(x)


@dataclasses.dataclass(frozen=True, eq=False)
class IdentifiedPhysicsPredictor:
    """The rigid body with identified parameters (``almpc.learning.identification.IdentifiedPhysics``).

    Inputs are the identified thrust map of the logged commands with the flight's battery voltage,
    delayed and lagged causally over the whole flight (the motor state at a window start is
    estimated from the commands before it, as an online predictor would); RK4 at the data step.

    Attributes:
        model: an ``IdentifiedPhysics`` (``thrusts(flight)``, ``vehicle``, ``parameters``).
        dt: integration step [s]; ``None`` adopts the data's step.
        substeps: RK4 steps per ``dt``.
    """

    model: object
    dt: float | None = None
    substeps: int = 1
    name: str = "physics_identified"

    def __post_init__(self):
        for attr in ("thrusts", "vehicle", "parameters"):
            if not hasattr(self.model, attr):
                raise ValueError(f"IdentifiedPhysicsPredictor.model: expected an IdentifiedPhysics with "
                                 f"{attr!r}, got {type(self.model).__name__}")
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f"IdentifiedPhysicsPredictor.dt: expected > 0 s or None, got {self.dt}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError("IdentifiedPhysicsPredictor.substeps: expected an integer >= 1, "
                             f"got {self.substeps}")
        object.__setattr__(self, "_vehicle", self.model.vehicle)  # built (and validated) once

    def at_dt(self, dt: float) -> IdentifiedPhysicsPredictor:
        return dataclasses.replace(self, dt=float(dt))

    def inputs(self, flight: FlightLog) -> np.ndarray:
        if flight.input_kind == "pwm" and self.model.base_vehicle.pwm_map is None:
            raise ValueError(f"{self.name}: flight {flight.name!r} logs PWM but vehicle "
                             f"{self.model.base_vehicle.name!r} has no pwm_map")
        return self.model.thrusts(flight)

    def step(self, x, u) -> np.ndarray:
        from almpc.learning.identification import rk4_step as identified_rk4_step

        x, u = _check_batch(x, u)
        if self.dt is None:
            raise ValueError(f"{self.name}: dt not set; call at_dt(data_dt) first")
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            x = identified_rk4_step(self.model, x, u, h, self._vehicle)
        return _normalised(x)


@dataclasses.dataclass(frozen=True, eq=False)
class ConstantVelocityPredictor:
    """``v_W`` and ``w_B`` held; ``p += dt v``; ``q <- q ⊗ exp(w dt / 2)`` (exact for constant ``w``).

    The baseline every model must beat: it uses no inputs.
    """

    dt: float | None = None
    name: str = "constant_velocity"

    def __post_init__(self):
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f"ConstantVelocityPredictor.dt: expected > 0 s or None, got {self.dt}")

    def at_dt(self, dt: float) -> ConstantVelocityPredictor:
        return dataclasses.replace(self, dt=float(dt))

    def inputs(self, flight: FlightLog) -> np.ndarray:
        return flight.u

    def step(self, x, u) -> np.ndarray:
        x, _ = _check_batch(x, u)
        if self.dt is None:
            raise ValueError(f"{self.name}: dt not set; call at_dt(data_dt) first")
        out = x.copy()
        out[:, P] = x[:, P] + self.dt * x[:, V]
        out[:, Q] = qt.boxplus(x[:, Q], self.dt * x[:, W])
        return out


# --- helpers ------------------------------------------------------------------------------------
def _battery_voltage(flight: FlightLog):
    """``flight.extras["vbat"]`` (or a legacy ``meta["vbat"]``) as ``(T,)`` [V], or None."""
    vbat = getattr(flight, "extras", {}).get("vbat", flight.meta.get("vbat"))
    return None if vbat is None else np.asarray(vbat, float)


def rk4(f, x, u, h: float) -> np.ndarray:
    """One classical RK4 step of ``x' = f(x, u)`` with ``u`` held for ``h`` seconds."""
    k1 = np.asarray(f(x, u), float)
    k2 = np.asarray(f(x + 0.5 * h * k1, u), float)
    k3 = np.asarray(f(x + 0.5 * h * k2, u), float)
    k4 = np.asarray(f(x + h * k3, u), float)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _normalised(x: np.ndarray) -> np.ndarray:
    """Unit quaternion part: RK4 drifts ``||q||`` by O(h^5); the log states are unit."""
    x = x.copy()
    x[:, Q] = x[:, Q] / np.linalg.norm(x[:, Q], axis=-1, keepdims=True)
    return x


def bind_step(predictor, data_dt: float) -> tuple[object, int]:
    """``(predictor, step_every)``: model-free predictors adopt the data step (``step_every = 1``);
    a learned model's ``dt`` must be a whole multiple ``step_every`` of the data step.

    Raises ValueError when it is not (within 0.1 %).
    """
    if predictor.dt is None:
        return predictor.at_dt(data_dt), 1
    ratio = predictor.dt / data_dt
    m = int(round(ratio))
    if m < 1 or abs(ratio - m) > 1e-3 * ratio:
        raise ValueError(f"{predictor.name}: model step dt = {predictor.dt} s is not a whole multiple of "
                         f"the data step {data_dt:.6g} s")
    return predictor, m
