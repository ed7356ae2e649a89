"""Residual MLP on a physics model (a baseline of the field, e.g. NanoBench Task 1 "Physics + Residual").

The nominal rigid-body model predicts the next state; an MLP (the same network as
:class:`~almpc.models.mlp.DiscreteTimeMLP`: 14 inputs, ELU hidden layers, 10 outputs) learns the
residual of the next ``[v, q, w]``:

    x_phys = RK4(f_nominal, x, T(u), dt)            T: the vehicle's PWM map for "pwm" inputs, else u [N]
    z      = [v, q (w >= 0), w, u]                  (14) the network sees the logged input as it is
    o      = (W_L phi(z_n) + b_L) * output_std + output_mean                  (10)
    [v', q_raw, w'] = base(x, x_phys) + o           base = [v, q, w] of x_phys, q on the side of canonical q
    q'     = s q_raw / ||q_raw||                    s = -1 when q_w < 0: stays on the input's sign side
    p'     = p_phys + dt/2 (v' - v_phys)             the physics position, its velocity corrected by the
                                                    trapezoid rule (= p + dt (v + v')/2 to O(dt^3); p is
                                                    not in the loss; without the correction the nominal
                                                    model's acceleration error of each step stays in p)

With a zero residual (``W_L = 0``, ``b_L = 0``, ``output_mean = 0``) the step is the physics step
(:func:`physics_next_state`) to rounding (tested). The physics model has no battery compensation, no
motor lag and no drag: the residual is trained to absorb them. Training targets:
:func:`residual_targets`; the network is fitted with the one-step loss (``almpc train --kind
residual_physics``).
"""

from __future__ import annotations

import dataclasses
from functools import cached_property

import numpy as np

from almpc.systems.nominal import rk4_step
from almpc.systems.state import P, Q, V, W

from .mlp import NY, NetworkFields, network_forward, rollout, validate_network_fields

PHYSICS = "nominal_rk4"  # the header's name of the physics model


def physics_thrusts(u, vehicle, input_kind: str) -> np.ndarray:
    """Rotor thrusts [N] ``(..., 4)`` of logged inputs ``u (..., 4)`` (PWM through the vehicle's map)."""
    u = np.asarray(u, float)
    if input_kind == "thrust":
        return u
    if vehicle.pwm_map is None:
        raise ValueError(f"input_kind: 'pwm' needs a vehicle with a PWM map, {vehicle.name!r} has none")
    return vehicle.pwm_map.thrust(u)


def physics_next_state(x, u, dt: float, vehicle, input_kind: str) -> np.ndarray:
    """The nominal model's next state ``(..., 13)``: one RK4 step of ``dt`` [s], unit quaternion."""
    out = rk4_step(np.asarray(x, float), physics_thrusts(u, vehicle, input_kind), dt, vehicle)
    out[..., Q] = out[..., Q] / np.linalg.norm(out[..., Q], axis=-1, keepdims=True)
    return out


def _base_outputs(x, x_next) -> np.ndarray:
    """``[v, q, w] (..., 10)`` of ``x_next`` with ``q`` on the side of the canonical (w >= 0) ``q`` of ``x``
    (the convention of ``almpc.learning.datasets.next_state_outputs``, tested equal)."""
    x, x_next = np.asarray(x, float), np.asarray(x_next, float)
    q_now = x[..., Q]
    q_now = np.where(q_now[..., :1] < 0, -q_now, q_now)
    q = x_next[..., Q]
    q = np.where(np.sum(q * q_now, axis=-1, keepdims=True) < 0, -q, q)
    return np.concatenate([x_next[..., V], q, x_next[..., W]], axis=-1)


def residual_targets(x_now, u_now, x_next, dt: float, vehicle, input_kind: str) -> np.ndarray:
    """The un-normalised outputs ``o (..., 10)`` that map ``x_now`` to ``x_next``: logged minus physics."""
    x_phys = physics_next_state(x_now, u_now, dt, vehicle, input_kind)
    return _base_outputs(x_now, x_next) - _base_outputs(x_now, x_phys)


@dataclasses.dataclass(frozen=True, eq=False)
class ResidualPhysicsMLP(NetworkFields):
    """Weights and normalisation of the residual network, the physics model named by ``vehicle``.

    Attributes:
        weights, biases: as :class:`~almpc.models.mlp.DiscreteTimeMLP` (``W_1 (H_1, 14)`` .. ``W_L (10, H)``).
        input_mean, input_std (14,), output_mean, output_std (10,): normalisation.
        dt: model step [s]. input_kind: "thrust" [N] or "pwm". vehicle: the vehicle whose nominal
            parameters (mass, inertia, allocation, PWM map) the physics model uses.
    """

    input_kind: str = "thrust"
    vehicle: str = "paper250"
    input_map: object = None  # see DiscreteTimeMLP.input_map

    def __post_init__(self):
        validate_network_fields(self, NY)
        self.physics_vehicle  # noqa: B018 - an unknown vehicle fails here, not at the first step

    @cached_property
    def physics_vehicle(self):
        from almpc.systems.vehicles import get_vehicle

        return get_vehicle(self.vehicle)

    def residual(self, x, u) -> np.ndarray:
        """The de-normalised network output ``o (..., 10)``."""
        return network_forward(self, x, u)

    def physics_step(self, x, u) -> np.ndarray:
        return physics_next_state(x, u, self.dt, self.physics_vehicle, self.input_kind)

    def step(self, x, u) -> np.ndarray:
        """``x_{t+1}``: ``(..., 13), (..., 4) -> (..., 13)`` (module docstring)."""
        x = np.asarray(x, float)
        x_phys = self.physics_step(x, u)
        o = _base_outputs(x, x_phys) + self.residual(x, u)
        side = np.where(x[..., 6:7] < 0, -1.0, 1.0)  # back to the input quaternion's sign side
        q_next = side * o[..., 3:7] / np.linalg.norm(o[..., 3:7], axis=-1, keepdims=True)
        p_next = x_phys[..., P] + (0.5 * self.dt) * (o[..., 0:3] - x_phys[..., V])
        return np.concatenate([p_next, o[..., 0:3], q_next, o[..., 7:10]], axis=-1)

    def rollout(self, x0, U) -> np.ndarray:
        """Open-loop rollout from ``x0 (..., 13)`` under ``U (..., T, 4)`` -> ``(..., T+1, 13)``."""
        return rollout(self.step, x0, U)


__all__ = ["PHYSICS", "ResidualPhysicsMLP", "physics_next_state", "physics_thrusts", "residual_targets"]
