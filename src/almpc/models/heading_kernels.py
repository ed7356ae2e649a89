"""Compiled (numba) heading-frame rotations of states, for the control loop's hot paths.

The same mathematics as :func:`almpc.models.heading.heading_twist` and
:func:`almpc.models.heading.rotate_states` (tested equal to 1e-15), without numpy's per-call
overhead (~20 us per call for one state): used by the compiled unscented transform
(:mod:`almpc.uncertainty.fast`), the online learner's targets and the MPC's heading wrapper.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def heading_twists(X):
    """``(M, 2)`` twists ``(q_w, q_z) / n`` of the rows of ``X (M, 13)``."""
    CS = np.empty((X.shape[0], 2))
    for i in range(X.shape[0]):
        n = math.sqrt(X[i, 6] ** 2 + X[i, 9] ** 2)
        CS[i, 0], CS[i, 1] = X[i, 6] / n, X[i, 9] / n
    return CS


@nb.njit(**_JIT)
def rotate_states(X, CS, sign):
    """Rows of ``X (M, 13)`` rotated by the yaw of the twists ``CS (M, 2)``; ``sign = -1``: by the
    inverse (into the heading frame), ``+1``: back to the world frame."""
    out = X.copy()
    for i in range(X.shape[0]):
        c, s = CS[i, 0], sign * CS[i, 1]
        cc, ss = c * c - s * s, 2.0 * c * s
        for k in (0, 3):
            out[i, k] = cc * X[i, k] - ss * X[i, k + 1]
            out[i, k + 1] = ss * X[i, k] + cc * X[i, k + 1]
        qw, qx, qy, qz = X[i, 6], X[i, 7], X[i, 8], X[i, 9]
        out[i, 6], out[i, 7] = c * qw - s * qz, c * qx - s * qy
        out[i, 8], out[i, 9] = c * qy + s * qx, c * qz + s * qw
    return out


@nb.njit(**_JIT)
def transition_in_heading_frame(x_prev, x_now):
    """``(x_prev_h, x_now_h)``: both states ``(13,)`` in the heading frame of ``x_prev``."""
    X = np.empty((2, 13))
    X[0], X[1] = x_prev, x_now
    CS = heading_twists(X[:1])
    CS2 = np.empty((2, 2))
    CS2[0], CS2[1] = CS[0], CS[0]
    out = rotate_states(X, CS2, -1.0)
    return out[0].copy(), out[1].copy()


@nb.njit(**_JIT)
def state_in_heading_frame(x):
    """One state ``x (13,)`` in its own heading frame."""
    X = x.reshape(1, 13)
    return rotate_states(X, heading_twists(X), -1.0)[0].copy()
