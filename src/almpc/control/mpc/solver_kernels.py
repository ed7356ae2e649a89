"""Compiled (numba) bookkeeping of one SQP-RTI iteration: warm-start shift and QP assembly.

Each function replaces a sequence of 5-20 small numpy operations of :class:`MPCSolver` (about
1-4 us each on arrays of 20 x 13) by one call, with the same scalar arithmetic in the same order
(element-wise subtractions and products, no FMA contraction, no reassociation), so the results
are bitwise those of the numpy expressions they replace (tests/control/mpc/test_solver_kernels.py).

First call compiles (``cache=True``: once per machine, then loaded from cache).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def interpolate_guess(X, U, intervals):
    """The guess ``X (N+1, 13)``, ``U (N, 4)`` moved ``intervals`` (> 0) shooting intervals forward.

    Stage ``k`` takes the linear interpolation at ``s = clip(k + intervals, 0, N)`` between stages
    ``floor(s)`` and ``floor(s) + 1`` (capped at the last), the last stage held: as
    ``(1 - a) X[i0] + a X[i0 + 1]`` with ``a = s - i0``.
    """
    N = U.shape[0]
    Xs, Us = np.empty_like(X), np.empty_like(U)
    for k in range(N + 1):
        s = min(max(k + intervals, 0.0), float(N))
        i0 = min(int(math.floor(s)), N - 1)
        a = s - i0
        for c in range(X.shape[1]):
            Xs[k, c] = (1 - a) * X[i0, c] + a * X[i0 + 1, c]
    for k in range(N):
        s = min(max(k + intervals, 0.0), float(N - 1))
        j0 = min(int(math.floor(s)), N - 1)
        j1 = min(j0 + 1, N - 1)  # the input held after the last stage
        b = s - j0
        for c in range(U.shape[1]):
            Us[k, c] = (1 - b) * U[j0, c] + b * U[j1, c]
    return Xs, Us


@nb.njit(**_JIT)
def all_finite(a):
    """Whether every element of ``a`` (any shape) is finite."""
    for v in a.ravel():
        if not math.isfinite(v):
            return False
    return True


@nb.njit(**_JIT)
def fill_qp(X, U, x_ref, u_ref, weights, u_weights, lm, Xn, A, B, x_lb, x_ub, u_lb, u_ub, idx_bx, fill_cost,
            write_Q, dA, dB, db, dQ, dq, dr, dlbx, dubx, dlbu, dubu):
    """The delta-form QP data of one SQP iteration, in place; False (nothing written) if the
    linearisation ``Xn (N, 13)``, ``A (N, 13, 13)``, ``B (N, 13, 4)`` has a NaN or inf.

    ``b = Xn - X[1:]``; ``r = (U - u_ref) u_weights``; box bounds of the deltas
    ``lbx = x_lb - X[:, idx_bx]``, ``ubx = x_ub - X[:, idx_bx]``, ``lbu = u_lb - U``, ``ubu = u_ub - U``.
    ``fill_cost`` (the raw residual ``x - x_ref``): ``q = (X - x_ref) weights`` and, with
    ``write_Q``, ``Q_k = diag(weights_k + lm)``.
    """
    N = U.shape[0]
    if not (all_finite(Xn) and all_finite(A) and all_finite(B)):
        return False
    dA[...] = A
    dB[...] = B
    for k in range(N):
        for i in range(X.shape[1]):
            db[k, i] = Xn[k, i] - X[k + 1, i]
        for j in range(U.shape[1]):
            dr[k, j] = (U[k, j] - u_ref[k, j]) * u_weights[j]
            dlbu[k, j] = u_lb - U[k, j]
            dubu[k, j] = u_ub - U[k, j]
    for k in range(N + 1):
        for n in range(idx_bx.shape[0]):
            xb = X[k, idx_bx[n]]
            dlbx[k, n] = x_lb[n] - xb
            dubx[k, n] = x_ub[n] - xb
    if fill_cost:
        for k in range(N + 1):
            for i in range(X.shape[1]):
                dq[k, i] = (X[k, i] - x_ref[k, i]) * weights[k, i]
        if write_Q:
            dQ[...] = 0.0
            for k in range(N + 1):
                for i in range(X.shape[1]):
                    dQ[k, i, i] = weights[k, i] + lm
    return True


@nb.njit(**_JIT)
def step_size(dx, du):
    """``(finite, max |[dx, du]|)`` of a QP step: False and NaN when an element is NaN or inf."""
    step = 0.0
    for a in (dx.ravel(), du.ravel()):
        for v in a:
            if not math.isfinite(v):
                return False, math.nan
            step = max(step, abs(v))
    return True, step


@nb.njit(**_JIT)
def quaternion_flips(x_ref, x0):
    """``(any, flip (N+1,))``: the stages of ``x_ref (N+1, 13)`` whose quaternion (columns 6:10)
    must change sign so that each lies in the hemisphere of the one before, the first in ``x0``'s.

    ``flip[k]`` is the parity of the negative dot products up to stage ``k``.
    """
    n = x_ref.shape[0]
    flip = np.zeros(n, dtype=np.bool_)
    d = 0.0
    for c in range(6, 10):
        d += x_ref[0, c] * x0[c]
    odd = d < 0
    flip[0] = any_flip = odd
    for k in range(1, n):
        d = 0.0
        for c in range(6, 10):
            d += x_ref[k, c] * x_ref[k - 1, c]
        if d < 0:
            odd = not odd
        flip[k] = odd
        any_flip = any_flip or odd
    return any_flip, flip
