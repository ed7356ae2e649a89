"""Compiled (numba) value and Jacobians of the learned model's step for all MPC stages at once.

The same mathematics as ``LearnedDynamics._linearize_network_numpy`` (the numpy reference, tested
equal to 1e-12): for each stage ``m`` of ``X (M, 13)``, ``U (M, 4)``

    z = [v, s q, w, u]  (s = sign of q_w: the canonical quaternion)     (14)
    a_1 = W_1' z + b_1'  (input normalisation folded into layer 1),  h_l = ELU(a_l)
    o = (W_L h + b_L) * output_std + output_mean  (+ z[:10] for a residual network)
    x_next = [p + dt v (euler) | p + dt/2 (v + v') (trapezoid),  v',  q_raw / |q_raw|,  w']

and the Jacobians ``A = d x_next / d x (M, 13, 13)``, ``B = d x_next / d u (M, 13, 4)`` by reverse
mode: the 10 output rows are propagated backwards through the layers (10 rows instead of 14
columns), then the sign flip, the position rows and the quaternion normalisation are applied.

Why compiled: the numpy version is ~40 small array operations (~1 us each) around its GEMMs; here
the GEMMs stay BLAS calls (``np.dot``: hand-written numba loops measured 2-6x slower than OpenBLAS
on these shapes) and everything element-wise (ELU, slopes, sign flip, assembly of ``[A | B]``,
quaternion normalisation) runs in compiled loops, one call per linearisation.

First call compiles (``cache=True``: a few seconds once per machine, then loaded from cache).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@nb.njit(**_JIT)
def _network_input(X, U):
    """``z (M, 14) = [v, s q, w, u]`` and ``s (M,)``, ``s = sign(q_w)``: the network sees ``q_w >= 0``."""
    M = X.shape[0]
    z, sign = np.empty((M, 14)), np.empty(M)
    for m in range(M):
        s = -1.0 if X[m, 6] < 0 else 1.0
        sign[m] = s
        for k in range(3):
            z[m, k], z[m, 7 + k] = X[m, 3 + k], X[m, 10 + k]
        for k in range(4):
            z[m, 3 + k], z[m, 10 + k] = s * X[m, 6 + k], U[m, k]
    return z, sign


@nb.njit(**_JIT)
def _elu_inplace(a, bias):
    """``a (M, n) + bias`` -> ``ELU`` in place; returns the slopes ``ELU' (M, n)``.

    ``ELU(a) = a`` with slope 1 for ``a > 0``, else ``expm1(a)`` with slope ``expm1(a) + 1``
    (the numpy reference's expressions, so both round alike)."""
    slope = np.empty_like(a)
    for m in range(a.shape[0]):
        for j in range(a.shape[1]):
            v = a[m, j] + bias[j]
            if v > 0.0:
                a[m, j], slope[m, j] = v, 1.0
            else:
                e = math.expm1(v)
                a[m, j], slope[m, j] = e, e + 1.0
    return slope


@nb.njit(**_JIT)
def _scale_rows(G, slope, ny):
    """``G (M*ny, n) *= slope[m]`` for the ``ny`` rows of each stage ``m`` (``slope (M, n)``)."""
    for m in range(slope.shape[0]):
        for r in range(ny):
            for c in range(slope.shape[1]):
                G[m * ny + r, c] *= slope[m, c]


@nb.njit(**_JIT)
def _layer(params, layout, layer):
    """Hidden layer ``layer``'s ``W (n_out, n_in)`` and ``b (n_out,)`` as views into ``params``."""
    n_out, n_in, off = layout[3 * layer + 1], layout[3 * layer + 2], layout[3 * layer + 3]
    end = off + n_out * n_in
    return params[off:end].reshape((n_out, n_in)), params[end:end + n_out]


@nb.njit(**_JIT)
def _network_jacobian(z, params, layout, W_last, b_last):
    """Outputs ``o (M, 10)`` (de-normalised, before the residual) and ``J (M*10, 14) = d o / d z``.

    Forward pass per layer for all stages, then reverse mode: the 10 output rows of every stage
    stacked, one GEMM per layer (BLAS through ``np.dot``; hand loops were 2-6x slower here)."""
    M, L = z.shape[0], layout[0]
    out_mean, out_std = params[0:10], params[10:20]
    h = z
    slopes = []
    for layer in range(L):
        Wl, bl = _layer(params, layout, layer)
        a = np.dot(h, Wl.T)  # transposed views go to BLAS as they are (no copy)
        slopes.append(_elu_inplace(a, bl))
        h = a
    o = np.dot(h, W_last.T)
    n_last = W_last.shape[1]
    G = np.empty((M * 10, n_last))  # d o / d a_L, stage-major: row m*10 + r
    s_last = slopes[L - 1]
    for m in range(M):
        for r in range(10):
            o[m, r] = (o[m, r] + b_last[r]) * out_std[r] + out_mean[r]
            for j in range(n_last):
                G[m * 10 + r, j] = (out_std[r] * W_last[r, j]) * s_last[m, j]
    for layer in range(L - 1, 0, -1):
        G = np.dot(G, _layer(params, layout, layer)[0])
        _scale_rows(G, slopes[layer - 1], 10)
    return o, np.dot(G, _layer(params, layout, 0)[0])


@nb.njit(**_JIT)
def _linearize(X, U, params, layout, W_last, b_last, dt, residual, trapezoid):
    """``X_next (M, 13)``, ``A (M, 13, 13)``, ``B (M, 13, 4)`` of the network step (module doc).

    ``params``, ``layout``: the packed constants of :func:`pack_layers` (hidden layers, layer 1
    with the input normalisation folded in, and the output de-normalisation). ``W_last (10, H)``,
    ``b_last (10,)``: the last layer; ``dt`` [s]; ``residual``, ``trapezoid``: the model's options.
    """
    M = X.shape[0]
    z, sign = _network_input(X, U)
    o, J = _network_jacobian(z, params, layout, W_last, b_last)
    ab = np.empty((13, 17))  # [A | B] of one stage; rows 3:13 the outputs, columns 3:17 the inputs
    Xn, A, B = np.empty((M, 13)), np.empty((M, 13, 13)), np.empty((M, 13, 4))
    half_dt = 0.5 * dt
    for m in range(M):
        for i in range(13):
            for c in range(17):
                ab[i, c] = 0.0
        for k in range(3):
            ab[k, k] = 1.0
            ab[k, 3 + k] = half_dt if trapezoid else dt
        for r in range(10):
            for c in range(14):
                ab[3 + r, 3 + c] = J[m * 10 + r, c]
        if residual:
            for r in range(10):
                o[m, r] += z[m, r]
                ab[3 + r, 3 + r] += 1.0
        if sign[m] < 0:  # chain rule through the sign flip of q
            for r in range(3, 13):
                for c in range(6, 10):
                    ab[r, c] = -ab[r, c]
        if trapezoid:  # p' = p + dt/2 (v + v'): plus dt/2 dv'/d[x, u] (velocity rows are final here)
            for k in range(3):
                for c in range(17):
                    ab[k, c] += half_dt * ab[3 + k, c]
        # q' = q_raw / |q_raw|: d/dq_raw = (I - qn qn') / |q_raw| on the quaternion rows 6:10
        q0, q1, q2, q3 = o[m, 3], o[m, 4], o[m, 5], o[m, 6]
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        qn0, qn1, qn2, qn3 = q0 / norm, q1 / norm, q2 / norm, q3 / norm
        for c in range(17):
            proj = qn0 * ab[6, c] + qn1 * ab[7, c] + qn2 * ab[8, c] + qn3 * ab[9, c]
            ab[6, c] = (ab[6, c] - qn0 * proj) / norm
            ab[7, c] = (ab[7, c] - qn1 * proj) / norm
            ab[8, c] = (ab[8, c] - qn2 * proj) / norm
            ab[9, c] = (ab[9, c] - qn3 * proj) / norm
        for k in range(3):
            if trapezoid:
                Xn[m, k] = X[m, k] + half_dt * (X[m, 3 + k] + o[m, k])
            else:
                Xn[m, k] = X[m, k] + dt * X[m, 3 + k]
            Xn[m, 3 + k], Xn[m, 10 + k] = o[m, k], o[m, 7 + k]
        Xn[m, 6], Xn[m, 7], Xn[m, 8], Xn[m, 9] = qn0, qn1, qn2, qn3
        for i in range(13):
            for c in range(13):
                A[m, i, c] = ab[i, c]
            for c in range(4):
                B[m, i, c] = ab[i, 13 + c]
    return Xn, A, B


def pack_layers(layers, output_mean, output_std) -> tuple[np.ndarray, np.ndarray]:
    """All constants of the kernel in one ``float64`` vector and its ``int64`` layout.

    ``params = [output_mean (10), output_std (10), W_1 (row-major), b_1, W_2, b_2, ...]``,
    ``layout = [L, (n_out, n_in, offset of W) per layer]``. Why packed: numba unboxes every array
    argument (and a tuple of arrays costs ~1 us more per call), so two arrays instead of ~10.
    """
    chunks = [np.asarray(output_mean, float).reshape(10), np.asarray(output_std, float).reshape(10)]
    layout, off = [len(layers)], 20
    for W, b in layers:
        W, b = np.asarray(W, float), np.asarray(b, float)
        if b.shape != (W.shape[0],):
            raise ValueError(f"layers: expected b ({W.shape[0]},) for W {W.shape}, got {b.shape}")
        layout += [W.shape[0], W.shape[1], off]
        chunks += [W.ravel(), b]
        off += W.size + b.size
    return np.concatenate(chunks), np.array(layout, dtype=np.int64)


class CompiledLearnedJacobians:
    """The compiled linearisation of one network's hidden layers (the last layer is per call).

    Args:
        layers: ``[(W_1 (n_1, 14), b_1), (W_2 (n_2, n_1), b_2), ...]`` hidden layers, the input
            normalisation already folded into layer 1 (``LearnedDynamics._layers``).
        output_mean, output_std: ``(10,)`` output de-normalisation. dt: model step [s].
        residual, trapezoid: the model's ``residual`` and ``position_update == "trapezoid"``.
    """

    def __init__(self, layers, output_mean, output_std, dt: float, residual: bool, trapezoid: bool):
        self._params, self._layout = pack_layers(layers, output_mean, output_std)
        self._options = (float(dt), bool(residual), bool(trapezoid))

    def __call__(self, X, U, W_last, b_last):
        """``X_next (M, 13)``, ``A (M, 13, 13)``, ``B (M, 13, 4)`` for ``X (M, 13)``, ``U (M, 4)``."""
        return _linearize(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(U, dtype=float),
                          self._params, self._layout, np.ascontiguousarray(W_last, dtype=float),
                          np.ascontiguousarray(b_last, dtype=float), *self._options)
