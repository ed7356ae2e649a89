"""Compiled (numba) heading-frame wrapper of the learned model's linearisation.

The same mathematics as :func:`almpc.models.heading.to_heading_frame` and
:func:`almpc.models.heading.heading_linearization` (tested equal to 1e-12), written as loops over
the block structure of ``T_t^{-1} = blockdiag(R, R, L(t), I)``: ``R`` rotates only the x-y pair
of a 3-vector and ``L(t)`` is the 4 x 4 left product with ``t = [c, 0, 0, s]`` (the states
themselves are rotated by :mod:`almpc.models.heading_kernels`). The numpy version spends ~0.5 ms
on 20 stages in small-array overhead; this one a few microseconds.

    X_h, CS = to_heading_frame(X)                          # (M, 13), (M, 2)
    X_next, A, B = from_heading_frame(X, X_next_h, CS, A_h, B_h)
"""

from __future__ import annotations

import numba as nb
import numpy as np

from almpc.models.heading_kernels import heading_twists, rotate_states, rotate_vector

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def _rotate_rows(M, c, s, out):
    """``out = T^{-1} M`` for ``M (13, n)`` and the twist ``[c, 0, 0, s]``: each column rotated."""
    for j in range(M.shape[1]):
        rotate_vector(M[:, j], c, s, out[:, j])


@nb.njit(**_JIT)
def _rotate_columns(M, c, s, out):
    """``out = M T`` for ``M (n, 13)``, ``T = (T^{-1})^T``: row ``i`` of the product is ``T^{-1} M[i]``."""
    _rotate_rows(M.T, c, s, out.T)


@nb.njit(**_JIT)
def _yaw_generator(x, g):
    """``G(x) (13,)`` of :func:`almpc.models.heading.yaw_generator`."""
    g[:] = 0.0
    for k in (0, 3):
        g[k] = -x[k + 1]
        g[k + 1] = x[k]
    g[6], g[7], g[8], g[9] = -0.5 * x[9], -0.5 * x[8], 0.5 * x[7], 0.5 * x[6]


def to_heading_frame(X):
    """``(X_h (M, 13), CS (M, 2))``: each state in its own heading frame, and its twist ``(c, s)``."""
    CS = heading_twists(X)
    return rotate_states(X, CS, -1.0), CS


@nb.njit(**_JIT)
def from_heading_frame(X, X_next_h, CS, A_h, B_h):
    """World ``X_next (M, 13)``, ``A (M, 13, 13)``, ``B (M, 13, 4)`` from the heading-frame step.

    ``A = A_w + (G(x') - A_w G(x)) dpsi/dx^T`` with ``A_w = T^{-1} A_h T`` (almpc.models.heading).
    """
    M = X.shape[0]
    X_next = rotate_states(X_next_h, CS, 1.0)
    A = np.empty_like(A_h)
    B = np.empty_like(B_h)
    tmp = np.empty((13, 13))
    g, gn = np.empty(13), np.empty(13)
    for m in range(M):
        c, s = CS[m, 0], CS[m, 1]
        _rotate_rows(A_h[m], c, s, tmp)
        _rotate_columns(tmp, c, s, A[m])
        _rotate_rows(B_h[m], c, s, B[m])
        _yaw_generator(X[m], g)
        _yaw_generator(X_next[m], gn)
        qw, qz = X[m, 6], X[m, 9]
        n2 = qw * qw + qz * qz
        dw, dz = -2.0 * qz / n2, 2.0 * qw / n2  # d psi / d q_w, d psi / d q_z
        for i in range(13):
            acc = gn[i]
            for k in range(13):
                acc -= A[m, i, k] * g[k]
            A[m, i, 6] += acc * dw
            A[m, i, 9] += acc * dz
    return X_next, A, B
