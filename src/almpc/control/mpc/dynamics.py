"""Pluggable discrete-time dynamics for the MPC, each with batched value and Jacobians.

Every model maps ``M`` (state, input) pairs at once, which is what a shooting method needs:
all ``N`` stages are linearised in one call of a few stacked matrix products.

    step(X (M,13), U (M,4), params)      -> X_next (M,13)
    linearize(X, U, params)              -> X_next (M,13), A (M,13,13) = dX_next/dX, B (M,13,4)
    casadi_step()                        -> casadi.Function F(x, u, *params) -> x_next  (NLP reference)
    default_params()                     -> the parameters used when a solve passes none
    dt                                   -> the model step [s], or None: "one step per shooting interval"

``params`` is ``None`` for the physics models and ``(W_last (10,H), b_last (10,))`` for the
learned one: the online learner's last layer enters as data, nothing is rebuilt.
"""

from __future__ import annotations

import os
import shutil
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from almpc.models import heading
from almpc.models import symbolic as mlp_symbolic
from almpc.models.mlp import NY, DiscreteTimeMLP, next_position
from almpc.systems import nominal
from almpc.systems.state import NU, NX, P, Q, V, W
from almpc.systems.vehicles import GRAVITY, Vehicle

from . import heading_jacobians
from .learned_jacobians import CompiledLearnedJacobians


def c_compiler() -> str | None:
    """The system C compiler (``$CC``, cc, gcc or clang), or None."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


@runtime_checkable
class Dynamics(Protocol):
    dt: float | None

    def step(self, X: np.ndarray, U: np.ndarray, params=None) -> np.ndarray: ...

    def linearize(self, X: np.ndarray, U: np.ndarray, params=None): ...

    def casadi_step(self) -> ca.Function: ...

    def default_params(self): ...


# --- nominal rigid body, RK4, hand-derived Jacobians -------------------------------------------
def _skew(a: np.ndarray) -> np.ndarray:
    """``[a]_x (M, 3, 3)`` of ``a (M, 3)``."""
    z = np.zeros(a.shape[0])
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1),
                     np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], axis=1)


def nominal_jacobians(X: np.ndarray, U: np.ndarray, vehicle: Vehicle):
    """Continuous-time ``f (M,13)``, ``df/dx (M,13,13)``, ``df/du (M,13,4)`` of :func:`nominal.dynamics`.

    Uses the non-unit rotation ``R(q) = Q(q)/||q||^2`` of the model, differentiated exactly.
    """
    M = X.shape[0]
    q, w = X[:, Q], X[:, W]
    qw, qx, qy, qz = q.T
    n2 = np.einsum("mi,mi->m", q, q)
    A_alloc = vehicle.allocation_matrix
    wrench = U @ A_alloc.T
    thrust = wrench[:, 0]
    # third column of the (non-unit) rotation: num / ||q||^2
    num = np.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), qw**2 - qx**2 - qy**2 + qz**2], -1)
    dnum = 2.0 * np.stack([np.stack([qy, qz, qw, qx], -1),
                           np.stack([-qx, -qw, qz, qy], -1),
                           np.stack([qw, -qx, -qy, qz], -1)], axis=1)  # (M, 3, 4)
    r3 = num / n2[:, None]
    dr3 = dnum / n2[:, None, None] - 2.0 * num[:, :, None] * q[:, None, :] / (n2**2)[:, None, None]
    J = vehicle.inertia
    Jw = w * J
    f = np.empty((M, NX))
    f[:, P] = X[:, V]
    f[:, V] = r3 * (thrust / vehicle.mass)[:, None]
    f[:, 5] -= GRAVITY
    # q' = 0.5 q (x) [0, w] = 0.5 Omega(w) q = 0.5 Xi(q) w
    Omega = np.zeros((M, 4, 4))
    Omega[:, 0, 1:] = -w
    Omega[:, 1:, 0] = w
    Omega[:, 1:, 1:] = -_skew(w)
    Xi = np.empty((M, 4, 3))
    Xi[:, 0, :] = -q[:, 1:]
    Xi[:, 1:, :] = qw[:, None, None] * np.eye(3) + _skew(q[:, 1:])
    f[:, Q] = 0.5 * np.einsum("mij,mj->mi", Omega, q)
    f[:, W] = (wrench[:, 1:] - np.cross(w, Jw)) / J

    Fx = np.zeros((M, NX, NX))
    Fx[:, 0:3, 3:6] = np.eye(3)
    Fx[:, 3:6, 6:10] = dr3 * (thrust / vehicle.mass)[:, None, None]
    Fx[:, 6:10, 6:10] = 0.5 * Omega
    Fx[:, 6:10, 10:13] = 0.5 * Xi
    # d(w x Jw)/dw = [w]_x diag(J) - [Jw]_x
    Fx[:, 10:13, 10:13] = -(_skew(w) * J[None, None, :] - _skew(Jw)) / J[None, :, None]
    Fu = np.zeros((M, NX, NU))
    Fu[:, 3:6, :] = (r3 / vehicle.mass)[:, :, None] * A_alloc[0][None, None, :]
    Fu[:, 10:13, :] = (A_alloc[1:] / J[:, None])[None]
    return f, Fx, Fu


class NominalDynamics:
    """The rigid-body model of :mod:`almpc.systems.nominal` integrated with RK4 (input held).

    Args:
        vehicle: its parameters.
        dt: RK4 step [s]; ``None`` (default): one RK4 step per shooting interval.
        backend: how Jacobians are computed: "jit" (CasADi AD of the RK4 step, compiled once with
            the system C compiler, ~20 us for 20 stages), "numpy" (hand-derived, batched, no
            compiler, ~1 ms), or "auto" (jit when a C compiler is found).
    """

    def __init__(self, vehicle: Vehicle, dt: float | None = None, backend: str = "auto"):
        if dt is not None and not dt > 0:
            raise ValueError(f"NominalDynamics.dt: expected > 0 s or None, got {dt}")
        if backend not in ("auto", "jit", "numpy"):
            raise ValueError(f"NominalDynamics.backend: expected 'auto', 'jit' or 'numpy', got {backend!r}")
        self.vehicle, self.dt, self.backend = vehicle, dt, backend
        self._h = dt
        self._compiled = None
        if dt is not None and (backend == "jit" or (backend == "auto" and c_compiler() is not None)):
            try:
                self._compiled = CasadiDynamics(nominal.discrete_function(vehicle, dt, 1), dt, jit=True)
            except RuntimeError:  # the compiler exists but CasADi's JIT build failed
                if backend == "jit":
                    raise
                self._compiled = None  # "auto": the numpy Jacobians

    def with_step(self, dt: float) -> NominalDynamics:
        return NominalDynamics(self.vehicle, dt, self.backend)

    def default_params(self):
        return None

    def step(self, X, U, params=None) -> np.ndarray:
        return nominal.rk4_step(X, U, self._require_dt(), self.vehicle)

    def linearize(self, X, U, params=None):
        if self._compiled is not None:
            return self._compiled.linearize(X, U)
        return self.linearize_numpy(X, U)

    def linearize_numpy(self, X, U):
        """Hand-derived batched RK4 Jacobians (the reference the compiled path is tested against)."""
        h, veh = self._require_dt(), self.vehicle
        eye = np.eye(NX)
        k1, F1, G1 = nominal_jacobians(X, U, veh)
        X2 = X + 0.5 * h * k1
        k2, F2, G2 = nominal_jacobians(X2, U, veh)
        dk2x, dk2u = F2 @ (eye + 0.5 * h * F1), F2 @ (0.5 * h * G1) + G2
        X3 = X + 0.5 * h * k2
        k3, F3, G3 = nominal_jacobians(X3, U, veh)
        dk3x, dk3u = F3 @ (eye + 0.5 * h * dk2x), F3 @ (0.5 * h * dk2u) + G3
        X4 = X + h * k3
        k4, F4, G4 = nominal_jacobians(X4, U, veh)
        dk4x, dk4u = F4 @ (eye + h * dk3x), F4 @ (h * dk3u) + G4
        Xn = X + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        A = eye + h / 6.0 * (F1 + 2 * dk2x + 2 * dk3x + dk4x)
        B = h / 6.0 * (G1 + 2 * dk2u + 2 * dk3u + dk4u)
        return Xn, A, B

    def casadi_step(self) -> ca.Function:
        return nominal.discrete_function(self.vehicle, self._require_dt(), 1)

    def _require_dt(self) -> float:
        if self._h is None:
            raise ValueError("NominalDynamics.dt: not set; the solver sets it to the shooting interval")
        return self._h


# --- the learned network -----------------------------------------------------------------------
class LearnedDynamics:
    """:class:`DiscreteTimeMLP` with all stages' Jacobians as stacked matrix products (BLAS).

    The Jacobian of the 10 outputs is propagated backwards (reverse mode: 10 rows instead of 14
    columns) with all stages stacked, ``(M*10, width) @ W_k``: one GEMM per layer for all stages.
    Computed by the compiled kernel of :mod:`.learned_jacobians` (``compiled = True``, default) or
    the numpy reference :meth:`_linearize_network_numpy`.
    ``params = (W_last, b_last)`` or ``None`` (the model's own last layer).
    """

    def __init__(self, model: DiscreteTimeMLP):
        if not isinstance(model, DiscreteTimeMLP):
            raise ValueError(f"LearnedDynamics.model: expected a DiscreteTimeMLP, got {type(model).__name__}")
        self.model, self.dt = model, model.dt
        W1 = model.weights[0] / model.input_std[None, :]  # input normalisation folded into layer 1
        b1 = model.biases[0] - W1 @ model.input_mean
        self._layers = [(W1, b1)] + list(zip(model.weights[1:-1], model.biases[1:-1], strict=True))
        self._AB_template = np.zeros((NX, NX + NU))
        self._AB_template[0:3, 0:3] = np.eye(3)
        # p' = p + dt v (euler) or p + dt/2 (v + v') (trapezoid: plus dt/2 dv'/d[x, u], added below)
        self._trapezoid = model.position_update == "trapezoid"
        self._AB_template[0:3, 3:6] = (0.5 if self._trapezoid else 1.0) * model.dt * np.eye(3)
        self._eye10 = np.eye(10)
        # compiled linearisation (learned_jacobians, equal to the numpy reference to 1e-12, ~3x
        # faster for 20 stages); set False for _linearize_network_numpy
        self.compiled = True
        self._compiled_jacobians = CompiledLearnedJacobians(self._layers, model.output_mean, model.output_std,
                                                            model.dt, model.residual, self._trapezoid)

    def default_params(self):
        return self.model.last_layer

    def check_last_layer(self, params):
        """Validated ``(W_last, b_last)``; ``None`` -> the model's own."""
        if params is None:
            return self.model.last_layer
        W, b = params
        W, b = np.asarray(W, float), np.asarray(b, float)
        want = self.model.weights[-1].shape
        if W.shape != want or b.shape != (want[0],):
            raise ValueError(f"last_layer: expected W {want} and b ({want[0]},), got {W.shape} and {b.shape}")
        return W, b

    def step(self, X, U, params=None) -> np.ndarray:
        W, b = self.check_last_layer(params)
        return self.model.step(X, U, W, b)

    def linearize(self, X, U, params=None):
        W_last, b_last = self.check_last_layer(params)
        if self.model.frame == "heading":  # x' = T_t^{-1} g(T_t x, u): almpc.models.heading
            X = np.ascontiguousarray(X, dtype=float)
            X_h, cs = heading_jacobians.to_heading_frame(X)
            Xn_h, A_h, B_h = self._linearize_network(X_h, U, W_last, b_last)
            return heading_jacobians.from_heading_frame(X, Xn_h, cs, A_h, B_h)
        return self._linearize_network(X, U, W_last, b_last)

    def linearize_heading_numpy(self, X, U, params=None):
        """The heading-frame wrapper of :meth:`linearize` in numpy (the compiled one's reference)."""
        W_last, b_last = self.check_last_layer(params)
        X_h, cs = heading.to_heading_frame(X)
        Xn_h, A_h, B_h = self._linearize_network(X_h, U, W_last, b_last)
        Xn = heading.from_heading_frame(Xn_h, cs)
        return (Xn, *heading.heading_linearization(X, Xn, cs, A_h, B_h))

    def _linearize_network(self, X, U, W_last, b_last):
        """``X_next (M,13), A (M,13,13), B (M,13,4)`` of the network step in its own input frame
        (see :meth:`linearize`): compiled unless ``self.compiled`` is False."""
        if self.compiled:
            return self._compiled_jacobians(X, U, W_last, b_last)
        return self._linearize_network_numpy(X, U, W_last, b_last)

    def _linearize_network_numpy(self, X, U, W_last, b_last):
        """The numpy reference of :meth:`_linearize_network` (batched GEMMs, reverse mode)."""
        mdl, M = self.model, X.shape[0]
        flipped = X[:, 6] < 0  # the network sees the canonical quaternion (q_w >= 0)
        any_flipped = bool(flipped.any())
        z = np.empty((M, 14))
        z[:, :10], z[:, 10:] = X[:, 3:13], U
        if any_flipped:
            z[flipped, 3:7] *= -1.0
        # forward pass; ELU(a) = max(a, 0) + expm1(min(a, 0)) and ELU'(a) = expm1(min(a, 0)) + 1
        h, slopes = z, []
        for Wk, bk in self._layers:
            a = h @ Wk.T
            a += bk
            e = np.expm1(np.minimum(a, 0.0))
            h = np.maximum(a, 0.0)
            h += e
            e += 1.0
            slopes.append(e)
        o = h @ W_last.T
        o += b_last
        o *= mdl.output_std
        o += mdl.output_mean
        # reverse mode, all stages in one GEMM per layer: G = d o / d a_k, shape (M, 10, width)
        G = (mdl.output_std[:, None] * W_last)[None] * slopes[-1][:, None, :]
        for (Wk, _), d in zip(self._layers[:0:-1], slopes[-2::-1], strict=True):
            G = (G.reshape(M * NY, -1) @ Wk).reshape(M, NY, -1)
            G *= d[:, None, :]
        # [A | B] = d x_next / d [x, u], shape (M, 13, 17); rows 3:13 are the network's outputs
        AB = np.empty((M, NX, NX + NU))
        AB[:] = self._AB_template
        AB[:, 3:13, 3:17] = (G.reshape(M * NY, -1) @ self._layers[0][0]).reshape(M, NY, 14)
        if mdl.residual:
            o += z[:, :10]
            AB[:, 3:13, 3:13] += self._eye10
        if any_flipped:  # chain rule through the sign flip of q
            AB[flipped, 3:13, 6:10] *= -1.0
        if self._trapezoid:  # the velocity rows are final here (normalisation touches only q)
            AB[:, 0:3] += (0.5 * mdl.dt) * AB[:, 3:6]
        q_raw = o[:, 3:7]
        norm = np.sqrt(np.einsum("mi,mi->m", q_raw, q_raw))
        qn = q_raw / norm[:, None]
        # normalisation q / |q|: d/dq = (I - qn qn') / |q|, applied to the quaternion rows
        rows = AB[:, 6:10]
        rows -= qn[:, :, None] * np.einsum("mi,mij->mj", qn, rows)[:, None, :]
        rows /= norm[:, None, None]
        Xn = np.empty((M, NX))
        Xn[:, P] = next_position(X[:, P], X[:, V], o[:, 0:3], mdl.dt, mdl.position_update)
        Xn[:, V], Xn[:, Q], Xn[:, W] = o[:, 0:3], qn, o[:, 7:10]
        return Xn, AB[:, :, :NX], AB[:, :, NX:]

    def casadi_step(self) -> ca.Function:
        return mlp_symbolic.step_function(self.model, last_layer_as_parameter=True)


# --- the learned network with the rigid body's input path outside what the data excite ----------
INPUT_PRIORS = ("none", "rigid_body")


def _thrust_axis(q: np.ndarray):
    """Body z in the world ``r3 (M, 3)`` of (not necessarily unit) quaternions ``q (M, 4)`` and
    ``d r3 / d q (M, 3, 4)`` (``R = Q(q)/||q||^2`` as :func:`nominal_jacobians`)."""
    qw, qx, qy, qz = q.T
    n2 = np.einsum("mi,mi->m", q, q)
    num = np.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), qw**2 - qx**2 - qy**2 + qz**2], -1)
    dnum = 2.0 * np.stack([np.stack([qy, qz, qw, qx], -1),
                           np.stack([-qx, -qw, qz, qy], -1),
                           np.stack([qw, -qx, -qy, qz], -1)], axis=1)
    r3 = num / n2[:, None]
    dr3 = dnum / n2[:, None, None] - (2.0 / n2**2)[:, None, None] * num[:, :, None] * q[:, None, :]
    return r3, dr3


class InputPriorDynamics:
    """A learned model whose response to the input comes from the rigid body where the data cannot tell.

    On logs flown with an onboard rate loop (the NanoBench Crazyflie flights) the differential
    thrusts barely vary and lead the rates they cause by tens of ms, so the network's body-rate
    response to them is 2-20 % of the rigid body's (docs/results_prediction.md); and the collective
    thrust varies by a few mN around hover, so outside that band the network extrapolates (at
    +30 % mass the learned ``dv_z/dt`` is 5 m/s^2 off and ``dv_z'/dv_z`` unstable). Here the network
    sees only the collective thrust, clipped to its training band, and the rigid body adds the rest:

        c    = mean(u),  c_bar = clip(c, c_lo, c_hi),  u_bar = c_bar 1      (c_lo, c_hi: mean -+ k std
                                                                             of the training inputs)
        x'   = net(x, u_bar)                                                 (the wrapped LearnedDynamics)
        v'  += dt / m  R(q) e_z  sum(u - u_bar)                              thrust beyond the band [N]
        w'  += dt J^-1 tau(u - u_bar)                                         the torques, per the allocation
        p'  += dt/2 (that v' term) for a trapezoid model

    ``m``, ``J`` and the allocation are the vehicle's nominal (identified) ones. Inside the band the
    collective response is the network's (the data identify it); the torque path is always the
    rigid body's. The unscented transform keeps the network with the applied input; the online
    learner learns this planned model (:meth:`network_transition`;
    ``ActiveLearningOptions.learn_planned_model=False``: the network with the applied input).

    Args:
        learned: the wrapped :class:`LearnedDynamics`.
        vehicle: nominal parameters (mass [kg], inertia [kg m^2], allocation).
        band_std: ``k`` [training stds], > 0.
    """

    def __init__(self, learned: LearnedDynamics, vehicle: Vehicle, band_std: float = 2.0):
        if not isinstance(learned, LearnedDynamics):
            raise ValueError(f"InputPriorDynamics.learned: expected a LearnedDynamics, "
                             f"got {type(learned).__name__}")
        if not (np.isfinite(band_std) and band_std > 0):
            raise ValueError(f"InputPriorDynamics.band_std: expected > 0 training stds, got {band_std}")
        self.learned, self.model, self.dt, self.vehicle = learned, learned.model, learned.dt, vehicle
        mean, std = self.model.input_mean[10:14], self.model.input_std[10:14]
        # std of the mean of the four thrusts <= mean of their stds: the band is not narrower than the data's
        self.band = (float(mean.mean() - band_std * std.mean()), float(mean.mean() + band_std * std.mean()))
        alloc = vehicle.allocation_matrix
        self._Bw = self.dt * alloc[1:4] / vehicle.inertia[:, None]  # (3, 4) rad/s per N over one step
        self._kv = self.dt / vehicle.mass  # m/s per N over one step
        self._trapezoid = self.model.position_update == "trapezoid"

    @property
    def torque_map(self) -> np.ndarray:
        """``(3, 4)`` [rad/s per N]: the body-rate change over one step per newton of each rotor's
        thrust off the clipped collective."""
        return self._Bw.copy()

    @property
    def thrust_gain(self) -> float:
        """[m/s per N]: the speed change along body z over one step per newton of thrust beyond the band."""
        return self._kv

    def default_params(self):
        return self.learned.default_params()

    def check_last_layer(self, params):
        return self.learned.check_last_layer(params)

    def _split(self, U):
        U = np.asarray(U, float)
        c = U.mean(axis=1)
        c_bar = np.clip(c, *self.band)
        inside = ((c > self.band[0]) & (c < self.band[1])).astype(float)
        return U, np.repeat(c_bar[:, None], 4, axis=1), inside

    def rigid_part(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        """The network's input ``U_bar (M, 4)`` [N] and the rigid body's addition to its next state
        ``(M, 13)`` (p, v, w rows; q rows 0) for states ``X (M, 13)`` and thrusts ``U (M, 4)`` [N]."""
        U, U_bar, _ = self._split(U)
        X = np.asarray(X, float)
        dU = U - U_bar
        offset = np.zeros((X.shape[0], NX))
        offset[:, V] = self._kv * _thrust_axis(X[:, Q])[0] * dU.sum(axis=1)[:, None]
        offset[:, W] = dU @ self._Bw.T
        if self._trapezoid:
            offset[:, P] = 0.5 * self.dt * offset[:, V]
        return U_bar, offset

    def step(self, X, U, params=None) -> np.ndarray:
        U_bar, offset = self.rigid_part(X, U)
        return self.learned.step(np.asarray(X, float), U_bar, params) + offset

    def network_transition(self, x, u, x_next) -> tuple[np.ndarray, np.ndarray]:
        """One observed transition ``x (13,) --u (4,) [N]--> x_next (13,)`` as the network is asked to
        predict it in the plan: its input ``u_bar (4,)`` and its target ``x_next`` less the rigid
        body's part ``(13,)``. What the online learner learns from, so that it adapts the model the
        MPC plans with (``step(x, u) = x_next`` exactly when the network maps ``x, u_bar`` to the target)."""
        U_bar, offset = self.rigid_part(np.asarray(x, float)[None], np.asarray(u, float)[None])
        return U_bar[0], np.asarray(x_next, float) - offset[0]

    def linearize(self, X, U, params=None):
        U, U_bar, inside = self._split(U)
        X = np.ascontiguousarray(X, dtype=float)
        Xn, A, B = self.learned.linearize(X, U_bar, params)
        # the network's input Jacobian through u_bar = clip(mean(u)) 1: its column sum / 4 inside the band
        B = np.repeat((inside[:, None] * B.sum(axis=2) / 4.0)[:, :, None], 4, axis=2)
        dU = U - U_bar
        r3, dr3 = _thrust_axis(X[:, Q])
        excess = dU.sum(axis=1)
        dv = self._kv * r3 * excess[:, None]
        dv_du = self._kv * r3[:, :, None] * (1.0 - inside)[:, None, None] * np.ones(4)  # (M, 3, 4)
        dv_dq = self._kv * dr3 * excess[:, None, None]
        Xn[:, V] += dv
        Xn[:, W] += dU @ self._Bw.T
        A[:, 3:6, 6:10] += dv_dq
        B[:, 3:6] += dv_du
        B[:, 10:13] += self._Bw[None] - (inside[:, None, None] * self._Bw.sum(axis=1)[None, :, None] / 4.0)
        if self._trapezoid:
            Xn[:, P] += 0.5 * self.dt * dv
            A[:, 0:3, 6:10] += 0.5 * self.dt * dv_dq
            B[:, 0:3] += 0.5 * self.dt * dv_du
        return Xn, A, B

    def casadi_step(self) -> ca.Function:
        F = self.learned.casadi_step()
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        Wl = ca.SX.sym("W_last", *self.model.weights[-1].shape)
        bl = ca.SX.sym("b_last", self.model.weights[-1].shape[0])
        c_bar = ca.fmin(ca.fmax(ca.sum1(u) / 4.0, self.band[0]), self.band[1])
        du = u - c_bar
        q = x[6:10]
        qw, qx, qy, qz = q[0], q[1], q[2], q[3]
        r3 = ca.vertcat(2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx),
                        qw**2 - qx**2 - qy**2 + qz**2) / ca.dot(q, q)
        xn = F(x, ca.repmat(c_bar, 4, 1), Wl, bl)
        dv = self._kv * r3 * ca.sum1(du)
        dp = 0.5 * self.dt * dv if self._trapezoid else ca.SX.zeros(3)
        xn = xn + ca.vertcat(dp, dv, ca.SX.zeros(4), ca.mtimes(ca.DM(self._Bw), du))
        return ca.Function("input_prior_step", [x, u, Wl, bl], [xn],
                           ["x", "u", "W_last", "b_last"], ["x_next"])


# --- any CasADi function -----------------------------------------------------------------------
class CasadiDynamics:
    """Any CasADi ``F(x (13), u (4)) -> x_next (13)`` over ``dt`` [s]; Jacobians by CasADi AD.

    All stages are evaluated by one mapped function through ``Function.buffer()`` (no numpy <-> DM
    conversion): value and both Jacobians in one call.
    """

    def __init__(self, function: ca.Function, dt: float, *, jit: bool = False):
        if not isinstance(function, ca.Function):
            raise ValueError("CasadiDynamics.function: expected a casadi.Function, "
                             f"got {type(function).__name__}")
        if function.n_in() != 2 or function.size1_in(0) != NX or function.size1_in(1) != NU:
            sizes = [function.size_in(i) for i in range(function.n_in())]
            raise ValueError(f"CasadiDynamics.function: expected inputs x ({NX},), u ({NU},), got {sizes}")
        if not dt > 0:
            raise ValueError(f"CasadiDynamics.dt: expected > 0 s, got {dt}")
        self.function, self.dt = function, float(dt)
        # jit: the SX graph of value + Jacobians compiled once by the system C compiler (about 1 s
        # for the RK4 quadrotor, then ~1 us per stage); otherwise CasADi's virtual machine.
        sym = ca.SX if jit else ca.MX
        x, u = sym.sym("x", NX), sym.sym("u", NU)
        xn = function(x, u)
        # dense outputs: the buffers below are dense numpy arrays
        outputs = [ca.densify(xn), ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, u))]
        options = {}
        if jit:
            compiler = c_compiler()
            if compiler is None:
                raise ValueError("CasadiDynamics.jit: no C compiler found (set CC or install gcc); "
                                 "use jit=False")
            options = {"jit": True, "compiler": "shell", "jit_cleanup": True,
                       "jit_options": {"compiler": compiler, "flags": ["-O2"], "verbose": False}}
        self._lin = ca.Function("lin", [x, u], outputs, options)
        self._buffers: dict[int, tuple] = {}

    def default_params(self):
        return None

    def _buffer(self, M: int):
        if M not in self._buffers:
            fmap = self._lin.map(M)
            buf, trigger = fmap.buffer()
            xin, uin = np.zeros((M, NX)), np.zeros((M, NU))
            xn, ja, jb = np.zeros((M, NX)), np.zeros((M, NX, NX)), np.zeros((M, NU, NX))
            for i, arr in enumerate((xin, uin)):
                buf.set_arg(i, memoryview(arr))
            for i, arr in enumerate((xn, ja, jb)):
                buf.set_res(i, memoryview(arr))
            self._buffers[M] = (buf, trigger, xin, uin, xn, ja, jb)
        return self._buffers[M]

    def step(self, X, U, params=None) -> np.ndarray:
        return self.linearize(X, U)[0]

    def linearize(self, X, U, params=None):
        _, trigger, xin, uin, xn, ja, jb = self._buffer(X.shape[0])
        xin[...], uin[...] = X, U
        trigger()
        # casadi stores each (13, 13) Jacobian column-major: transpose the row-major view
        return xn.copy(), ja.transpose(0, 2, 1).copy(), jb.transpose(0, 2, 1).copy()

    def casadi_step(self) -> ca.Function:
        return self.function


def compose_steps(dynamics, X, U, params, steps: int):
    """Apply ``dynamics`` ``steps`` times with ``U`` held; Jacobians by the chain rule.

    Returns ``X_next (M,13), A (M,13,13), B (M,13,4)`` of the composed map.
    """
    Xn, A, B = dynamics.linearize(X, U, params)
    for _ in range(steps - 1):
        Xn, Aj, Bj = dynamics.linearize(Xn, U, params)
        A, B = Aj @ A, Aj @ B + Bj
    return Xn, A, B


def rollout_steps(dynamics, X, U, params, steps: int) -> np.ndarray:
    for _ in range(steps):
        X = dynamics.step(X, U, params)
    return X
