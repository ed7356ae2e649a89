"""The heading frame: a learned model that is exactly equivariant to the vehicle's yaw.

Without wind, a quadrotor's dynamics do not depend on where it points: rotating the whole state
about the world ``z`` axis (gravity) rotates the next state the same way. A network fed the world
frame state (the paper's) has to learn that from data covering every heading; one fed the state
expressed in the *heading frame* gets it by construction, so a model trained on yaw-0 flights is
valid at any yaw (docs/yaw_coverage.md: the mixed-propeller vehicle yaws 60 deg and a world-frame
model trained at yaw 0 crashes it).

The heading of ``q = [w, x, y, z]`` is its twist about world ``z`` (swing-twist decomposition
``q = t ⊗ s``)::

    t = [c, 0, 0, s] = [q_w, 0, 0, q_z] / sqrt(q_w^2 + q_z^2)      yaw psi = 2 atan2(q_z, q_w)
    s = t* ⊗ q = [n, c q_x + s q_y, c q_y - s q_x, 0],  n = sqrt(q_w^2 + q_z^2) >= 0

``s`` (the tilt, zero ``z`` component) does not change under ``q -> -q`` (``t`` flips with it), so
it needs no sign canonicalisation, and ``t ⊗ s = q`` exactly. The twist is defined except at
``q_w = q_z = 0`` (upside down), where the heading is undefined anyway.

A state ``x = [p, v, q, w]`` in the heading frame of twist ``t`` (rotation ``R_t`` about ``z``) is
``T_t x = [R_t^T p, R_t^T v, t* ⊗ q, w]`` (body rates are already yaw-invariant). The heading-frame
model is ``x' = T_t^{-1} g(T_t x, u)`` with ``g`` the world-frame network and ``t`` the twist of
``x``: the network sees velocities in the heading frame and the tilt only.

Derivatives (for the MPC): with ``G(y) = d/dpsi [rotation of y by psi] = [Omega p, Omega v,
e_z ⊗ q / 2, 0]`` (``Omega = [e_z]_x``) and ``A_w = T_t^{-1} A_g T_t``,

    dx'/dx = A_w + (G(x') - A_w G(x)) (d psi / dx)^T,    dx'/du = T_t^{-1} B_g,

since ``G`` commutes with rotations about ``z``. ``d psi/d q_w = -2 q_z / n^2``,
``d psi/d q_z = 2 q_w / n^2``, zero elsewhere. Everything batches over leading axes.
"""

from __future__ import annotations

import numpy as np

from almpc.systems.state import NX, P, Q, V

FRAMES = ("world", "heading")


def heading_twist(q) -> np.ndarray:
    """``(c, s) (..., 2)``: the twist ``t = [c, 0, 0, s]`` of quaternions ``q (..., 4)`` about world z.

    Raises ValueError where the twist is undefined (``q_w = q_z = 0``: the vehicle upside down).
    """
    q = np.asarray(q, float)
    cs = q[..., [0, 3]]
    n = np.sqrt(np.sum(cs * cs, axis=-1, keepdims=True))
    if np.any(n < 1e-9):
        raise ValueError("heading frame: the twist about world z is undefined for q_w = q_z = 0 "
                         "(vehicle upside down); expected |q_w| + |q_z| > 0")
    return cs / n


def rotation_z(cs) -> np.ndarray:
    """``R (..., 3, 3)``, the rotation of the twist ``cs (..., 2)``: yaw ``psi`` with ``c = cos(psi/2)``."""
    c, s = cs[..., 0], cs[..., 1]
    cc, ss, cs2 = c * c - s * s, 2.0 * c * s, np.zeros_like(c)
    one = np.ones_like(c)
    return np.stack([np.stack([cc, -ss, cs2], -1),
                     np.stack([ss, cc, cs2], -1),
                     np.stack([cs2, cs2, one], -1)], axis=-2)


def _twist_times(cs, q) -> np.ndarray:
    """``t ⊗ q`` for ``t = [c, 0, 0, s]``: ``(..., 2), (..., 4) -> (..., 4)``."""
    c, s = cs[..., :1], cs[..., 1:]
    qw, qx, qy, qz = (q[..., k:k + 1] for k in range(4))
    return np.concatenate([c * qw - s * qz, c * qx - s * qy, c * qy + s * qx, c * qz + s * qw], axis=-1)


def rotate_states(x, cs) -> np.ndarray:
    """``x (..., 13)`` rotated by the yaw of the twist ``cs (..., 2)``: ``T_t^{-1} x``.

    ``rotate_states(x, cs * [1, -1])`` is the inverse, ``T_t x`` (into the heading frame).
    """
    x = np.asarray(x, float)
    cs = np.asarray(cs, float)
    c, s = cs[..., 0:1], cs[..., 1:2]
    cc, ss = c * c - s * s, 2.0 * c * s
    out = np.array(x, copy=True)
    for block in (P, V):
        a, b = x[..., block][..., 0:1], x[..., block][..., 1:2]
        out[..., block.start:block.start + 2] = np.concatenate([cc * a - ss * b, ss * a + cc * b], axis=-1)
    out[..., Q] = _twist_times(cs, x[..., Q])
    return out


def to_heading_frame(x, cs=None) -> tuple[np.ndarray, np.ndarray]:
    """``(T_t x, cs)``: states ``x (..., 13)`` in the heading frame of ``cs`` (default: their own)."""
    x = np.asarray(x, float)
    cs = heading_twist(x[..., Q]) if cs is None else np.asarray(cs, float)
    return rotate_states(x, cs * np.array([1.0, -1.0])), cs


def from_heading_frame(x_h, cs) -> np.ndarray:
    """States ``x_h (..., 13)`` given in the heading frame of ``cs (..., 2)``, back in the world frame."""
    return rotate_states(x_h, cs)


def yaw_generator(x) -> np.ndarray:
    """``G(x) (..., 13)``: the derivative of ``x`` rotated by a yaw angle ``psi`` at ``psi = 0``."""
    x = np.asarray(x, float)
    g = np.zeros_like(x)
    for block in (P, V):
        g[..., block.start] = -x[..., block.start + 1]
        g[..., block.start + 1] = x[..., block.start]
    qw, qx, qy, qz = (x[..., Q.start + k] for k in range(4))
    g[..., Q] = 0.5 * np.stack([-qz, -qy, qx, qw], axis=-1)
    return g


def yaw_gradient(x) -> np.ndarray:
    """``d psi / d x (..., 13)`` of the yaw ``psi = 2 atan2(q_z, q_w)`` (only ``q_w``, ``q_z`` nonzero)."""
    x = np.asarray(x, float)
    qw, qz = x[..., Q.start], x[..., Q.start + 3]
    n2 = qw * qw + qz * qz
    d = np.zeros_like(x)
    d[..., Q.start] = -2.0 * qz / n2
    d[..., Q.start + 3] = 2.0 * qw / n2
    return d


def state_rotation_matrix(cs) -> np.ndarray:
    """``T_t^{-1} (..., 13, 13)``: the linear map of :func:`rotate_states` for the twist ``cs``."""
    cs = np.asarray(cs, float)
    R = rotation_z(cs)
    c, s = cs[..., 0], cs[..., 1]
    z = np.zeros_like(c)
    L = np.stack([np.stack([c, z, z, -s], -1), np.stack([z, c, -s, z], -1),
                  np.stack([z, s, c, z], -1), np.stack([s, z, z, c], -1)], axis=-2)
    T = np.zeros(cs.shape[:-1] + (NX, NX))
    T[..., 0:3, 0:3] = R
    T[..., 3:6, 3:6] = R
    T[..., 6:10, 6:10] = L
    T[..., 10:13, 10:13] = np.eye(3)
    return T


def heading_linearization(x, x_next, cs, A_h, B_h) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ``A (M, 13, 13)``, ``B (M, 13, 4)`` of ``x' = T_t^{-1} g(T_t x, u)`` (module doc).

    Args:
        x: ``(M, 13)`` world states; x_next: ``(M, 13)`` world next states.
        cs: ``(M, 2)`` the twists of ``x``.
        A_h, B_h: ``(M, 13, 13)``, ``(M, 13, 4)`` Jacobians of ``g`` in the heading frame.
    """
    T_inv = state_rotation_matrix(cs)
    T = np.swapaxes(T_inv, -1, -2)  # orthogonal
    A_w = T_inv @ A_h @ T
    correction = yaw_generator(x_next) - np.einsum("mij,mj->mi", A_w, yaw_generator(x))
    A = A_w + correction[:, :, None] * yaw_gradient(x)[:, None, :]
    return A, T_inv @ B_h


def check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise ValueError(f"frame: expected one of {FRAMES}, got {frame!r}")
    return frame
