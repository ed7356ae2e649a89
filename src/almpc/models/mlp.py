"""The learned discrete-time dynamics ``x_{t+1} = h(x_t, u_t; theta)`` (paper, III-A and IV).

This module is the numpy reference of the model; PyTorch (training), CasADi (MPC, IPOPT
reference) and ONNX are views of the same weights and match it to 1e-10 in float64.

One step, for ``x = [p, v, q, w]`` (13) and ``u`` (4, thrusts [N] or PWM, see ``input_kind``):

    z   = [v, q, w, u]                              (14)   q taken with w >= 0 (canonical sign)
    z_n = (z - input_mean) / input_std
    phi = ELU(W_{L-1} ... ELU(W_1 z_n + b_1) ...)     (H)    the features; theta^1..theta^{L-1}
    y   = W_L phi + b_L                             (10)   the last layer, learned online
    o   = y * output_std + output_mean
    [v', q_raw, w'] = o            (direct)   or   [v, q, w] + o   (residual)
    q'  = q_raw / ||q_raw||                        quaternion_output "normalised" (default): unit every step
    q'  = q_raw                                    quaternion_output "raw": the paper's Sec. III-A form,
                                                   R = Q(q_raw)/||q_raw||^2, never normalised along a rollout
    p'  = p + dt * v                               position_update "euler" (the paper's; default)
    p'  = p + dt * (v + v') / 2                    position_update "trapezoid" (v' the predicted velocity)

``frame = "heading"`` (beyond the paper; :mod:`almpc.models.heading`) wraps this step in the
state's heading frame, ``x' = T_t^{-1} h(T_t x, u)``: the network then sees the velocity in the
frame that yaws with the vehicle and the tilt quaternion (its ``z`` input is identically 0), and
the model is exactly equivariant to yaw. ``frame = "world"`` (default) is the paper's.

Position is not a network input and not in the training loss; the update only decides how the
predicted velocities are integrated. Explicit Euler at the paper250 model's 50 ms step makes
every multi-step position prediction lag by about ``dt/2 * (v_k - v_0)`` (docs/models.md).

Shapes: weights ``W_i (out, in)``, biases ``b_i (out,)``; all functions batch over leading axes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from almpc.systems.state import P, Q, V, W

from .heading import check_frame, from_heading_frame, to_heading_frame
from .input_map import validate_model_input_map

NZ = 14  # network input  [v, q, w, u]
NY = 10  # network output [v, q, w]


def elu(a):
    """ELU with alpha = 1 (paper, Sec. IV)."""
    return np.where(a > 0, a, np.expm1(np.minimum(a, 0.0)))


def elu_grad(a):
    return np.where(a > 0, 1.0, np.exp(np.minimum(a, 0.0)))


def network_input(x, u) -> np.ndarray:
    """``z = [v, q (w >= 0), w, u]`` from states ``(..., 13)`` and inputs ``(..., 4)``."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    q = x[..., Q]
    q = np.where(q[..., :1] < 0, -q, q)
    return np.concatenate([x[..., V], q, x[..., W], u], axis=-1)


def rollout(step, x0, U) -> np.ndarray:
    """Open-loop rollout of ``step(x (..., 13), u (..., 4)) -> x_next`` from ``x0 (..., 13)`` under
    ``U (..., T, 4)``: the states ``(..., T+1, 13)``, ``x0`` first."""
    x = np.asarray(x0, float)
    U = np.asarray(U)
    out = [x]
    for k in range(U.shape[-2]):
        x = step(x, U[..., k, :])
        out.append(x)
    return np.stack(out, axis=-2)


INPUT_KINDS = ("thrust", "pwm")
POSITION_UPDATES = ("euler", "trapezoid")
QUATERNION_OUTPUTS = ("normalised", "raw")


def next_quaternion(q_raw, quaternion_output: str, norm):
    """``q' (..., 4)`` from the raw output ``q_raw``: unit ("normalised") or as it is ("raw", the paper's
    non-unit form ``R = Q(q)/||q||^2``). ``norm(q) -> (..., 1)``: the framework's vector norm."""
    if quaternion_output == "raw":
        return q_raw
    return q_raw / norm(q_raw)


def next_position(p, v, v_next, dt: float, position_update: str):
    """``p' (..., 3)`` from ``p, v, v_next (..., 3)`` [m, m/s] over ``dt`` [s] (see module doc)."""
    if position_update == "trapezoid":
        return p + (0.5 * dt) * (v + v_next)
    return p + dt * v


def next_state_from_output(x, o, residual: bool, quaternion_output: str, dt: float,
                           position_update: str) -> np.ndarray:
    """The next state ``(..., 13)`` of ``x (..., 13)`` from the de-normalised network output
    ``o (..., 10)`` (module doc: residual or direct, the quaternion form, the position update)."""
    x = np.asarray(x, float)
    if residual:
        q = x[..., Q]
        q = np.where(q[..., :1] < 0, -q, q)
        o = o + np.concatenate([x[..., V], q, x[..., W]], axis=-1)
    q_next = next_quaternion(o[..., 3:7], quaternion_output,
                             lambda q: np.linalg.norm(q, axis=-1, keepdims=True))
    p_next = next_position(x[..., P], x[..., V], o[..., 0:3], dt, position_update)
    return np.concatenate([p_next, o[..., 0:3], q_next, o[..., 7:10]], axis=-1)


def validate_network_fields(model, n_out: int, n_in: int = NZ) -> None:
    """Check and freeze the fields shared by the discrete and continuous networks (in place).

    ``weights``/``biases`` become tuples of float arrays with consistent layer shapes from ``n_in``
    (14, or more for a history model) inputs to ``n_out`` outputs; normalisation vectors get their
    shapes checked (std > 0).
    """
    ws = tuple(np.array(w, dtype=float) for w in model.weights)
    bs = tuple(np.array(b, dtype=float) for b in model.biases)
    if len(ws) != len(bs) or len(ws) < 2:
        raise ValueError(f"weights/biases: expected equally many (>= 2) layers, got {len(ws)}/{len(bs)}")
    if ws[0].shape[1] != n_in or ws[-1].shape[0] != n_out:
        raise ValueError(f"weights: expected input width {n_in} and output width {n_out}, "
                         f"got {ws[0].shape[1]} and {ws[-1].shape[0]}")
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        if b.shape != (w.shape[0],) or (i and w.shape[1] != ws[i - 1].shape[0]):
            raise ValueError(f"layer {i}: inconsistent shapes W {w.shape}, b {b.shape}")
    object.__setattr__(model, "weights", ws)
    object.__setattr__(model, "biases", bs)
    for name, n in (("input_mean", n_in), ("input_std", n_in), ("output_mean", n_out), ("output_std", n_out)):
        a = np.array(getattr(model, name), dtype=float)
        if a.shape != (n,):
            raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
        if name.endswith("std") and not np.all(a > 0):
            raise ValueError(f"{name}: expected all > 0, got {a}")
        object.__setattr__(model, name, a)
    if not model.dt > 0:
        raise ValueError(f"dt: expected > 0 s, got {model.dt}")
    if model.input_kind not in INPUT_KINDS:
        raise ValueError(f"input_kind: expected one of {INPUT_KINDS}, got {model.input_kind!r}")
    validate_model_input_map(model)


@dataclasses.dataclass(frozen=True, eq=False)
class NetworkFields:
    """The fields every MLP model here starts with, in this order (positional construction relies on
    it): ``weights [W_1 .. W_L]`` (``W_i (out_i, in_i)``, ``W_1 (H_1, 14)``), ``biases [b_1 .. b_L]``,
    ``input_mean``, ``input_std (14,)``, ``output_mean``, ``output_std`` (the output width) and the
    model step ``dt`` [s]. Subclasses add their own fields and check all of them
    (:func:`validate_network_fields`)."""

    weights: tuple
    biases: tuple
    input_mean: np.ndarray
    input_std: np.ndarray
    output_mean: np.ndarray
    output_std: np.ndarray
    dt: float

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(w.shape[0] for w in self.weights[:-1])


def network_forward(model: NetworkFields, x, u) -> np.ndarray:
    """The whole network on ``z(x, u)``, de-normalised: ``(W_L phi + b_L) * output_std + output_mean``
    ``(..., n_out)`` from ``x (..., 13)``, ``u (..., 4)`` (the state as given: no heading frame)."""
    return network_output(model, network_input(x, u))


def network_output(model: NetworkFields, z) -> np.ndarray:
    """The whole network on a given network input ``z (..., n_in)``, de-normalised ``(..., n_out)``
    (:func:`network_forward` with ``z(x, u)``; a history model's ``z`` is wider)."""
    h = (z - model.input_mean) / model.input_std
    for w, b in zip(model.weights[:-1], model.biases[:-1], strict=True):
        h = elu(h @ w.T + b)
    return (h @ model.weights[-1].T + model.biases[-1]) * model.output_std + model.output_mean


@dataclasses.dataclass(frozen=True, eq=False)
class DiscreteTimeMLP(NetworkFields):
    """Weights and normalisation of the discrete-time model, with a numpy forward pass.

    Attributes:
        weights: ``[W_1, ..., W_L]``, ``W_i`` of shape ``(out_i, in_i)``; ``W_L (10, H)``.
        biases: ``[b_1, ..., b_L]``.
        input_mean, input_std: ``(14,)``. output_mean, output_std: ``(10,)``.
        dt: model step [s]. residual: output is an increment of ``[v, q, w]``.
        input_kind: "thrust" or "pwm". vehicle: vehicle name the model was trained for.
        position_update: "euler" (``p + dt v``, the paper's) or "trapezoid" (``p + dt (v + v')/2``).
        frame: "world" (the network sees the world-frame state, the paper's) or "heading" (the state
            in its own heading frame: exactly yaw-equivariant, see the module doc).
        quaternion_output: "normalised" (``q'`` unit every step, the default) or "raw" (the paper's
            non-unit output, Sec. III-A: ``R = Q(q)/||q||^2``, the norm carried along a rollout; the
            network then sees the non-unit ``q`` of the previous step).
        input_map: None, or the :class:`~almpc.models.input_map.InputMap` that turns a PWM log into
            this thrust-input model's inputs (the evaluation applies it; the MPC sends thrusts).
    """

    residual: bool = True
    input_kind: str = "thrust"
    vehicle: str = ""
    position_update: str = "euler"
    frame: str = "world"
    quaternion_output: str = "normalised"
    input_map: object = None

    def __post_init__(self):
        validate_network_fields(self, NY)
        check_frame(self.frame)
        if self.quaternion_output not in QUATERNION_OUTPUTS:
            raise ValueError(f"quaternion_output: expected one of {QUATERNION_OUTPUTS}, "
                             f"got {self.quaternion_output!r}")
        if self.position_update not in POSITION_UPDATES:
            raise ValueError(f"position_update: expected one of {POSITION_UPDATES}, "
                             f"got {self.position_update!r}")

    # --- structure ----------------------------------------------------------------------------
    @property
    def feature_dim(self) -> int:
        return self.weights[-1].shape[1]

    @property
    def last_layer(self) -> tuple[np.ndarray, np.ndarray]:
        """``(W_L (10, H), b_L (10,))``: the parameters the online learner adapts."""
        return self.weights[-1], self.biases[-1]

    def with_last_layer(self, W_last, b_last) -> DiscreteTimeMLP:
        return dataclasses.replace(self, weights=self.weights[:-1] + (np.asarray(W_last, float),),
                                   biases=self.biases[:-1] + (np.asarray(b_last, float),))

    # --- forward pass -------------------------------------------------------------------------
    def to_network_frame(self, x, reference=None) -> np.ndarray:
        """States ``x (..., 13)`` in the frame the network works in: unchanged ("world"), or in the
        heading frame of ``reference (..., 13)`` (default: of ``x`` itself) ("heading")."""
        x = np.asarray(x, float)
        if self.frame == "world":
            return x
        cs = None if reference is None else to_heading_frame(reference)[1]
        return to_heading_frame(x, cs)[0]

    def features(self, x, u) -> np.ndarray:
        """Last hidden activations ``phi (..., H)``."""
        h = (network_input(self.to_network_frame(x), u) - self.input_mean) / self.input_std
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = elu(h @ w.T + b)
        return h

    def output_from_features(self, x, phi, W_last=None, b_last=None) -> np.ndarray:
        """Next state ``(..., 13)`` from features; optional last layer overrides the stored one."""
        if self.frame == "heading":
            x_h, cs = to_heading_frame(x)
            return from_heading_frame(self.network_frame_output(x_h, phi, W_last, b_last), cs)
        return self.network_frame_output(x, phi, W_last, b_last)

    def network_frame_output(self, x, phi, W_last=None, b_last=None) -> np.ndarray:
        """The next state of ``x (..., 13)`` given in the network's frame, in that frame."""
        W_last = self.weights[-1] if W_last is None else W_last
        b_last = self.biases[-1] if b_last is None else b_last
        o = (phi @ np.asarray(W_last).T + b_last) * self.output_std + self.output_mean
        return next_state_from_output(x, o, self.residual, self.quaternion_output, self.dt,
                                      self.position_update)

    def step(self, x, u, W_last=None, b_last=None) -> np.ndarray:
        """``x_{t+1} = h(x_t, u_t)``: ``(..., 13), (..., 4) -> (..., 13)``."""
        return self.output_from_features(x, self.features(x, u), W_last, b_last)

    def rollout(self, x0, U) -> np.ndarray:
        """Open-loop rollout from ``x0 (..., 13)`` under inputs ``U (..., T, 4)`` -> ``(..., T+1, 13)``."""
        return rollout(self.step, x0, U)

