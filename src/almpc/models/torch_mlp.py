"""PyTorch views of the learned models, for training (same formulas as the numpy references).

:class:`TorchDiscreteMLP` mirrors :class:`almpc.models.mlp.DiscreteTimeMLP` and
:class:`TorchContinuousMLP` mirrors :class:`almpc.models.continuous.ContinuousTimeMLP`
operation by operation, so that in float64 they agree to rounding (tested to 1e-10).
Conversion both ways: ``TorchDiscreteMLP.from_numpy_model(m)`` / ``.to_numpy_model()``.

Training works in normalised output space: :meth:`normalized_output` maps the normalised
input ``z_n (B, 14)`` to ``y (B, n_out)``; the targets are normalised the same way.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from almpc.systems.state import P, Q, V, W

from .continuous import NA, ContinuousTimeMLP
from .heading import check_frame
from .history_mlp import HistoryMLP, history_width
from .mlp import NY, NZ, POSITION_UPDATES, QUATERNION_OUTPUTS, DiscreteTimeMLP, next_position, next_quaternion


def network_input(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``z = [v, q (w >= 0), w, u]`` from ``x (..., 13)`` and ``u (..., 4)``."""
    q = canonical_quaternion(x[..., Q])
    return torch.cat([x[..., V], q, x[..., W], u], dim=-1)


def canonical_quaternion(q: torch.Tensor) -> torch.Tensor:
    return torch.where(q[..., :1] < 0, -q, q)


def heading_twist(q: torch.Tensor) -> torch.Tensor:
    """``(c, s) (..., 2)``: the twist of ``q (..., 4)`` about world z (as ``heading.heading_twist``)."""
    cs = q[..., [0, 3]]
    return cs / torch.linalg.vector_norm(cs, dim=-1, keepdim=True)


def rotate_states(x: torch.Tensor, cs: torch.Tensor) -> torch.Tensor:
    """``x (..., 13)`` rotated by the yaw of the twist ``cs (..., 2)`` (as ``heading.rotate_states``)."""
    c, s = cs[..., 0:1], cs[..., 1:2]
    cc, ss = c * c - s * s, 2.0 * c * s

    def planar(a):  # rotate the x-y part of a 3-vector block
        ax, ay = a[..., 0:1], a[..., 1:2]
        return torch.cat([cc * ax - ss * ay, ss * ax + cc * ay, a[..., 2:3]], dim=-1)

    qw, qx, qy, qz = (x[..., k:k + 1] for k in range(6, 10))
    q = torch.cat([c * qw - s * qz, c * qx - s * qy, c * qy + s * qx, c * qz + s * qw], dim=-1)
    return torch.cat([planar(x[..., P]), planar(x[..., V]), q, x[..., W]], dim=-1)


def next_state_from_output(x: torch.Tensor, o: torch.Tensor, residual: bool, quaternion_output: str,
                           dt: float, position_update: str) -> torch.Tensor:
    """Torch twin of :func:`almpc.models.mlp.next_state_from_output`: the next state ``(..., 13)`` of
    ``x`` from the de-normalised network output ``o (..., 10)``."""
    if residual:
        o = o + torch.cat([x[..., V], canonical_quaternion(x[..., Q]), x[..., W]], dim=-1)
    q_next = next_quaternion(o[..., 3:7], quaternion_output,
                             lambda q: torch.linalg.vector_norm(q, dim=-1, keepdim=True))
    p_next = next_position(x[..., P], x[..., V], o[..., 0:3], dt, position_update)
    return torch.cat([p_next, o[..., 0:3], q_next, o[..., 7:10]], dim=-1)


class _NormalizedMLP(nn.Module):
    """Dense ELU network with input/output normalisation buffers (the shared core)."""

    def __init__(self, hidden_sizes, n_out: int, dtype=torch.float32, n_in: int = NZ):
        super().__init__()
        hidden_sizes = tuple(int(h) for h in hidden_sizes)
        if not hidden_sizes or min(hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes: expected one or more positive widths, got {hidden_sizes}")
        widths = (n_in, *hidden_sizes, n_out)
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=dtype)
                                    for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.register_buffer("input_mean", torch.zeros(n_in, dtype=dtype))
        self.register_buffer("input_std", torch.ones(n_in, dtype=dtype))
        self.register_buffer("output_mean", torch.zeros(n_out, dtype=dtype))
        self.register_buffer("output_std", torch.ones(n_out, dtype=dtype))

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(layer.out_features for layer in self.layers[:-1])

    def features_normalized(self, z_n: torch.Tensor) -> torch.Tensor:
        h = z_n
        for layer in self.layers[:-1]:
            h = nn.functional.elu(layer(h))
        return h

    def normalized_output(self, z_n: torch.Tensor) -> torch.Tensor:
        """``y (..., n_out)`` from the normalised input ``z_n (..., 14)``."""
        return self.layers[-1](self.features_normalized(z_n))

    def normalize_input(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.input_mean) / self.input_std

    def output(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """De-normalised network output ``o (..., n_out)``."""
        y = self.normalized_output(self.normalize_input(network_input(x, u)))
        return y * self.output_std + self.output_mean

    def set_normalization(self, input_mean, input_std, output_mean, output_std) -> None:
        for name, value in (("input_mean", input_mean), ("input_std", input_std),
                            ("output_mean", output_mean), ("output_std", output_std)):
            buf = getattr(self, name)
            buf.copy_(torch.as_tensor(np.asarray(value, dtype=float), dtype=buf.dtype))

    def _load_numpy(self, model) -> None:
        with torch.no_grad():
            for layer, w, b in zip(self.layers, model.weights, model.biases, strict=True):
                layer.weight.copy_(torch.as_tensor(w, dtype=layer.weight.dtype))
                layer.bias.copy_(torch.as_tensor(b, dtype=layer.bias.dtype))
            self.set_normalization(model.input_mean, model.input_std, model.output_mean, model.output_std)

    def _numpy_arrays(self) -> dict:
        def arr(t):
            return t.detach().cpu().to(torch.float64).numpy().copy()

        return dict(weights=tuple(arr(layer.weight) for layer in self.layers),
                    biases=tuple(arr(layer.bias) for layer in self.layers),
                    input_mean=arr(self.input_mean), input_std=arr(self.input_std),
                    output_mean=arr(self.output_mean), output_std=arr(self.output_std))


class TorchDiscreteMLP(_NormalizedMLP):
    """Torch twin of :class:`DiscreteTimeMLP` (``x (..., 13), u (..., 4) -> x_next (..., 13)``)."""

    def __init__(self, hidden_sizes=(64, 32, 32), *, dt: float, residual: bool = True,
                 input_kind: str = "thrust", vehicle: str = "", position_update: str = "euler",
                 frame: str = "world", quaternion_output: str = "normalised", dtype=torch.float32):
        super().__init__(hidden_sizes, NY, dtype)
        self.frame = check_frame(frame)
        if quaternion_output not in QUATERNION_OUTPUTS:
            raise ValueError(f"quaternion_output: expected one of {QUATERNION_OUTPUTS}, "
                             f"got {quaternion_output!r}")
        self.quaternion_output = quaternion_output
        if not dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {dt}")
        if position_update not in POSITION_UPDATES:
            raise ValueError(f"position_update: expected one of {POSITION_UPDATES}, got {position_update!r}")
        self.dt = float(dt)
        self.position_update = position_update
        self.residual = bool(residual)
        self.input_kind = input_kind
        self.vehicle = vehicle

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.frame == "heading":
            cs = heading_twist(x[..., Q])
            x_h = rotate_states(x, cs * torch.tensor([1.0, -1.0], dtype=cs.dtype))
            return rotate_states(self.network_frame_step(x_h, u), cs)
        return self.network_frame_step(x, u)

    def network_frame_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The step of a state given in the network's frame (the world frame's step)."""
        return next_state_from_output(x, self.output(x, u), self.residual, self.quaternion_output, self.dt,
                                      self.position_update)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(x, u)

    @classmethod
    def from_numpy_model(cls, model: DiscreteTimeMLP, dtype=torch.float64) -> TorchDiscreteMLP:
        net = cls(model.hidden_sizes, dt=model.dt, residual=model.residual, input_kind=model.input_kind,
                  vehicle=model.vehicle, position_update=model.position_update, frame=model.frame,
                  quaternion_output=model.quaternion_output, dtype=dtype)
        net._load_numpy(model)
        return net

    def to_numpy_model(self) -> DiscreteTimeMLP:
        return DiscreteTimeMLP(**self._numpy_arrays(), dt=self.dt, residual=self.residual,
                               input_kind=self.input_kind, vehicle=self.vehicle,
                               position_update=self.position_update, frame=self.frame,
                               quaternion_output=self.quaternion_output)


class TorchContinuousMLP(_NormalizedMLP):
    """Torch twin of :class:`ContinuousTimeMLP`: accelerations and their RK4 discretisation."""

    def __init__(self, hidden_sizes=(64, 32, 32), *, dt: float, input_kind: str = "thrust",
                 vehicle: str = "", dtype=torch.float32):
        super().__init__(hidden_sizes, NA, dtype)
        if not dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {dt}")
        self.dt = float(dt)
        self.input_kind = input_kind
        self.vehicle = vehicle

    def derivative(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        acc = self.output(x, u)
        q, w = x[..., Q], x[..., W]
        q_dot = 0.5 * quaternion_times_pure(q, w)
        return torch.cat([x[..., V], acc[..., 0:3], q_dot, acc[..., 3:6]], dim=-1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        dt = self.dt
        k1 = self.derivative(x, u)
        k2 = self.derivative(x + 0.5 * dt * k1, u)
        k3 = self.derivative(x + 0.5 * dt * k2, u)
        k4 = self.derivative(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.step(x, u)

    @classmethod
    def from_numpy_model(cls, model: ContinuousTimeMLP, dtype=torch.float64) -> TorchContinuousMLP:
        net = cls(model.hidden_sizes, dt=model.dt, input_kind=model.input_kind, vehicle=model.vehicle,
                  dtype=dtype)
        net._load_numpy(model)
        return net

    def to_numpy_model(self) -> ContinuousTimeMLP:
        return ContinuousTimeMLP(**self._numpy_arrays(), dt=self.dt, input_kind=self.input_kind,
                                 vehicle=self.vehicle)


def quaternion_times_pure(q: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``q x [0, w]`` for ``q (..., 4)`` [w, x, y, z] and ``w (..., 3)``."""
    qw, qv = q[..., :1], q[..., 1:]
    scalar = -(qv * w).sum(dim=-1, keepdim=True)
    vector = qw * w + torch.linalg.cross(qv, w, dim=-1)
    return torch.cat([scalar, vector], dim=-1)


def torch_model_from_numpy(model, dtype=torch.float64):
    """The torch twin of either numpy model kind."""
    if isinstance(model, DiscreteTimeMLP):
        return TorchDiscreteMLP.from_numpy_model(model, dtype)
    if isinstance(model, ContinuousTimeMLP):
        return TorchContinuousMLP.from_numpy_model(model, dtype)
    raise ValueError(f"model: expected a DiscreteTimeMLP or ContinuousTimeMLP, got {type(model).__name__}")


class TorchHistoryMLP(_NormalizedMLP):
    """Torch twin of :class:`~almpc.models.history_mlp.HistoryMLP` (training; same formula)."""

    def __init__(self, hidden_sizes=(64, 32, 32), *, dt: float, history: int = 5, input_kind: str = "thrust",
                 vehicle: str = "", dtype=torch.float32):
        if int(history) != history or history < 1:
            raise ValueError(f"history: expected an integer >= 1 past steps, got {history}")
        if not dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {dt}")
        super().__init__(hidden_sizes, NY, dtype, n_in=history_width(history))
        self.dt, self.history = float(dt), int(history)
        self.input_kind, self.vehicle = input_kind, vehicle

    def step(self, x, u, W_reg, U_reg):
        """The next state ``(n, 13)`` of ``x``, ``u`` and the register ``W_reg (n, k, 3)``,
        ``U_reg (n, k, 4)`` (most recent first)."""
        hist = torch.cat([W_reg, U_reg], dim=-1).reshape(x.shape[0], -1)
        z = torch.cat([network_input(x, u), hist], dim=-1)
        o = self.normalized_output(self.normalize_input(z)) * self.output_std + self.output_mean
        return next_state_from_output(x, o, True, "normalised", self.dt, "euler")

    def forward(self, X_hist, U_hist, x0, U):
        """As :meth:`HistoryMLP.predict`: ``(n, L, 13), (n, L, 4), (n, 13), (n, T, 4) -> (n, T+1, 13)``."""
        k = self.history
        W_reg = torch.flip(X_hist, dims=(1,))[:, :k, W]
        U_reg = torch.flip(U_hist, dims=(1,))[:, :k]
        x, out = x0, [x0]
        for j in range(U.shape[1]):
            x_next = self.step(x, U[:, j], W_reg, U_reg)
            W_reg = torch.cat([x[:, None, W], W_reg[:, :-1]], dim=1)
            U_reg = torch.cat([U[:, None, j], U_reg[:, :-1]], dim=1)
            x = x_next
            out.append(x)
        return torch.stack(out, dim=1)

    @classmethod
    def from_numpy_model(cls, model, dtype=torch.float64) -> TorchHistoryMLP:
        net = cls(model.hidden_sizes, dt=model.dt, history=model.history, input_kind=model.input_kind,
                  vehicle=model.vehicle, dtype=dtype)
        net._load_numpy(model)
        return net

    def to_numpy_model(self) -> HistoryMLP:
        return HistoryMLP(**self._numpy_arrays(), dt=self.dt, history=self.history,
                          input_kind=self.input_kind, vehicle=self.vehicle)
