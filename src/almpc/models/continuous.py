"""The continuous-time baseline (the paper's PI-MLP comparison, Sec. VI-A): numpy reference.

The same network as :class:`almpc.models.mlp.DiscreteTimeMLP` (same 14 inputs, same hidden
layers, ELU) predicts the accelerations ``a = [v_dot_W (3) [m/s^2], w_dot_B (3) [rad/s^2]]``:

    z   = [v, q (w >= 0), w, u]                  (14)
    a   = (W_L phi(z_n) + b_L) * output_std + output_mean     (6)

and is discretised with classical RK4 over ``dt`` (input held) of

    p' = v,   v' = a_v(x, u),   q' = 1/2 q x [0, w],   w' = a_w(x, u).

The quaternion is not renormalised inside or after the step, exactly like
:func:`almpc.systems.nominal.rk4_step`; the network sees the canonicalised (and, at the RK4
stages, slightly non-unit) quaternion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from almpc.geometry import quaternion as qt
from almpc.systems.state import Q, V, W

from .mlp import NetworkFields, network_forward, rollout, validate_network_fields

NA = 6  # network output [v_dot, w_dot]


def rk4(vector_field: Callable, x, u, dt: float) -> np.ndarray:
    """One classical RK4 step of ``x' = vector_field(x, u)`` with ``u`` held over ``dt`` [s]."""
    x = np.asarray(x, float)
    k1 = vector_field(x, u)
    k2 = vector_field(x + 0.5 * dt * k1, u)
    k3 = vector_field(x + 0.5 * dt * k2, u)
    k4 = vector_field(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def state_derivative(x, acc) -> np.ndarray:
    """``x' (..., 13)`` from the state ``x (..., 13)`` and accelerations ``acc (..., 6)``."""
    x, acc = np.asarray(x, float), np.asarray(acc, float)
    w = x[..., W]
    q_dot = 0.5 * qt.multiply(x[..., Q], np.concatenate([np.zeros(w.shape[:-1] + (1,)), w], axis=-1))
    return np.concatenate([x[..., V], acc[..., 0:3], q_dot, acc[..., 3:6]], axis=-1)


def continuous_step(accelerations: Callable, x, u, dt: float) -> np.ndarray:
    """RK4 step of the kinematics driven by ``accelerations(x, u) -> (..., 6)``."""
    return rk4(lambda xs, us: state_derivative(xs, accelerations(xs, us)), x, u, dt)


@dataclasses.dataclass(frozen=True, eq=False)
class ContinuousTimeMLP(NetworkFields):
    """Weights and normalisation of the continuous-time baseline, with a numpy forward pass.

    Attributes:
        weights: ``[W_1, ..., W_L]``, ``W_i (out_i, in_i)``; ``W_1 (H_1, 14)``, ``W_L (6, H)``.
        biases: ``[b_1, ..., b_L]``.
        input_mean, input_std: ``(14,)``. output_mean, output_std: ``(6,)`` [m/s^2, rad/s^2].
        dt: discretisation step [s]. input_kind: "thrust" or "pwm". vehicle: vehicle name.
    """

    input_kind: str = "thrust"
    vehicle: str = ""
    input_map: object = None  # see DiscreteTimeMLP.input_map

    def __post_init__(self):
        validate_network_fields(self, NA)

    def accelerations(self, x, u) -> np.ndarray:
        """``[v_dot_W, w_dot_B] (..., 6)`` from ``x (..., 13)``, ``u (..., 4)``."""
        return network_forward(self, x, u)

    def derivative(self, x, u) -> np.ndarray:
        """``x' (..., 13)``: kinematics plus the network's accelerations."""
        return state_derivative(x, self.accelerations(x, u))

    def step(self, x, u) -> np.ndarray:
        """``x_{t+1}`` by RK4 over ``dt``: ``(..., 13), (..., 4) -> (..., 13)``."""
        return continuous_step(self.accelerations, x, u, self.dt)

    def rollout(self, x0, U) -> np.ndarray:
        """Open-loop rollout from ``x0 (..., 13)`` under ``U (..., T, 4)`` -> ``(..., T+1, 13)``."""
        return rollout(self.step, x0, U)
