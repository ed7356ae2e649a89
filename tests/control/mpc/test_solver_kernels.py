"""The compiled SQP bookkeeping against the numpy expressions it replaced: bitwise equal."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.control.mpc.qp import QPData
from almpc.control.mpc.solver import BOUNDED_STATES, _align_quaternions
from almpc.control.mpc.solver_kernels import all_finite, fill_qp, interpolate_guess, step_size

N = 20


def numpy_interpolation(X_prev, U_prev, intervals):
    """The numpy warm-start shift of MPCSolver before it was compiled."""
    s = np.clip(np.arange(N + 1) + intervals, 0, N)
    i0 = np.minimum(np.floor(s).astype(int), N - 1)
    a = (s - i0)[:, None]
    X = (1 - a) * X_prev[i0] + a * X_prev[i0 + 1]
    Ue = np.vstack([U_prev, U_prev[-1:]])
    su = np.clip(np.arange(N) + intervals, 0, N - 1)
    j0 = np.minimum(np.floor(su).astype(int), N - 1)
    b = (su - j0)[:, None]
    return X, (1 - b) * Ue[j0] + b * Ue[j0 + 1]


@pytest.mark.parametrize("intervals", [0.2, 0.19999999999999973, 0.2000000000000001, 0.5, 1.7, 19.5, 25.3,
                                       1e-12])
def test_interpolated_shift_is_bitwise_the_numpy_one(intervals):
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(N + 1, 13)), rng.normal(size=(N, 4))
    Xs, Us = interpolate_guess(X, U, intervals)
    Xr, Ur = numpy_interpolation(X, U, intervals)
    np.testing.assert_array_equal(Xs, Xr)
    np.testing.assert_array_equal(Us, Ur)


def random_qp_inputs(rng):
    X, U = rng.normal(size=(N + 1, 13)), rng.normal(size=(N, 4))
    x_ref, u_ref = rng.normal(size=(N + 1, 13)), rng.normal(size=(N, 4))
    Xn, A, B = rng.normal(size=(N, 13)), rng.normal(size=(N, 13, 13)), rng.normal(size=(N, 13, 4))
    weights, u_weights = rng.uniform(size=(N + 1, 13)), rng.uniform(size=4)
    x_lb = -rng.uniform(1, 2, size=6)
    return X, U, x_ref, u_ref, weights, u_weights, Xn, A, B, x_lb, -x_lb


def fill(d, X, U, x_ref, u_ref, weights, u_weights, Xn, A, B, x_lb, x_ub, write_Q=True, lm=1e-4):
    return fill_qp(X, U, x_ref, u_ref, weights, u_weights, lm, Xn, A, B, x_lb, x_ub, 0.01, 1.1, d.idx_bx,
                   True, write_Q, d.A, d.B, d.b, d.Q, d.q, d.r, d.lbx, d.ubx, d.lbu, d.ubu)


def test_qp_fill_is_bitwise_the_numpy_one():
    rng = np.random.default_rng(1)
    X, U, x_ref, u_ref, weights, u_weights, Xn, A, B, x_lb, x_ub = random_qp_inputs(rng)
    d = QPData(N, 13, 4, BOUNDED_STATES)
    d.Q[...] = rng.normal(size=d.Q.shape)  # stale off-diagonals are cleared
    assert fill(d, X, U, x_ref, u_ref, weights, u_weights, Xn, A, B, x_lb, x_ub)
    Q = np.zeros_like(d.Q)
    Q[:, np.arange(13), np.arange(13)] = weights + 1e-4
    xb = X[:, BOUNDED_STATES]
    expected = {"A": A, "B": B, "b": Xn - X[1:], "Q": Q, "q": (X - x_ref) * weights,
                "r": (U - u_ref) * u_weights, "lbx": x_lb - xb, "ubx": x_ub - xb, "lbu": 0.01 - U,
                "ubu": 1.1 - U}
    for name, want in expected.items():
        np.testing.assert_array_equal(getattr(d, name), want, err_msg=name)
    # write_Q False leaves Q alone (the solver's weights did not change)
    assert fill(d, X, U, x_ref, u_ref, 2 * weights, u_weights, Xn, A, B, x_lb, x_ub, write_Q=False)
    np.testing.assert_array_equal(d.Q, Q)
    np.testing.assert_array_equal(d.q, (X - x_ref) * (2 * weights))


@pytest.mark.parametrize("bad", ["Xn", "A", "B"])
def test_qp_fill_rejects_a_non_finite_linearisation_and_writes_nothing(bad):
    rng = np.random.default_rng(2)
    X, U, x_ref, u_ref, weights, u_weights, Xn, A, B, x_lb, x_ub = random_qp_inputs(rng)
    arrays = {"Xn": Xn, "A": A, "B": B}
    arrays[bad].reshape(-1)[7] = np.inf if bad == "A" else np.nan
    d = QPData(N, 13, 4, BOUNDED_STATES)
    assert not fill(d, X, U, x_ref, u_ref, weights, u_weights, arrays["Xn"], arrays["A"], arrays["B"], x_lb,
                    x_ub)
    assert not d.A.any() and not d.b.any() and not d.q.any()


def test_step_size_and_finiteness():
    rng = np.random.default_rng(3)
    dx, du = rng.normal(size=(N + 1, 13)), rng.normal(size=(N, 4)) * 5
    finite, step = step_size(dx, du)
    assert finite and step == max(np.max(np.abs(dx)), np.max(np.abs(du)))
    du[3, 2] = -np.inf
    assert step_size(dx, du)[0] is False
    dx[0, 0] = np.nan
    finite, step = step_size(dx, du)
    assert not finite and np.isnan(step)
    assert all_finite(np.ones((2, 3, 4))) and not all_finite(np.array([[0.0, np.nan]]))


def numpy_aligned(x_ref, x0):
    """The numpy quaternion alignment of MPCSolver before it was compiled."""
    q = x_ref[:, 6:10]
    first = float(q[0] @ x0[6:10])
    consecutive = np.einsum("ij,ij->i", q[1:], q[:-1])
    if first >= 0 and consecutive.min() >= 0:
        return x_ref
    flip = np.cumprod(np.where(np.concatenate([[first], consecutive]) < 0, -1.0, 1.0)) < 0
    out = x_ref.copy()
    out[flip, 6:10] *= -1.0
    return out


@pytest.mark.parametrize("signs", ["none", "x0", "one stage", "alternating", "random"])
def test_quaternion_alignment_equals_the_numpy_one(signs):
    rng = np.random.default_rng(4)
    x_ref = rng.normal(size=(N + 1, 13))
    q = np.array([0.9, 0.1, -0.2, 0.3])
    x_ref[:, 6:10] = q + rng.normal(size=(N + 1, 4)) * 0.05  # one hemisphere
    x0 = rng.normal(size=13)
    x0[6:10] = q
    if signs == "x0":
        x0[6:10] *= -1
    elif signs == "one stage":
        x_ref[7, 6:10] *= -1
    elif signs == "alternating":
        x_ref[::2, 6:10] *= -1
    elif signs == "random":
        x_ref[rng.uniform(size=N + 1) < 0.5, 6:10] *= -1
    got, want = _align_quaternions(x_ref, x0), numpy_aligned(x_ref, x0)
    np.testing.assert_array_equal(got, want)
    assert (got is x_ref) == (signs == "none")
    assert np.all(np.einsum("ij,ij->i", got[1:, 6:10], got[:-1, 6:10]) > 0) and got[0, 6:10] @ x0[6:10] > 0
