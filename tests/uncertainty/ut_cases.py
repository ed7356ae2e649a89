"""Cases shared by the seeded (test_unscented.py) and property-based (test_unscented_properties.py)
tests of the unscented transform."""

from __future__ import annotations

import numpy as np

from almpc.geometry import quaternion as qt
from almpc.systems.state import DTHETA, DV, DW, P, Q, V, W, make_state


def random_state(rng) -> np.ndarray:
    """A state ``(13,)`` with standard-normal p, v, w and a uniformly drawn unit quaternion."""
    return make_state(rng.standard_normal(3), rng.standard_normal(3), qt.normalize(rng.standard_normal(4)),
                      rng.standard_normal(3))


def tangent_linear_map(rng, dt: float = 0.01):
    """``(fn, J)``: the batched map ``x' = [p + dt v, A v, q ⊗ r, B w]`` (``fn(X (n, 13)) -> (n, 13)``;
    random ``A``, ``B``, unit ``r``) and its exact tangent-space Jacobian ``J (12, 12)``; the map is
    linear in the tangent space, so the UT must give ``Sigma' = J Sigma J^T``."""
    A, B = rng.standard_normal((3, 3)), rng.standard_normal((3, 3))
    r = qt.normalize(rng.standard_normal(4))

    def fn(X):
        return np.concatenate([X[:, P] + dt * X[:, V], X[:, V] @ A.T, qt.multiply(X[:, Q], r), X[:, W] @ B.T],
                              axis=1)

    J = np.zeros((12, 12))
    J[0:3, 0:3] = np.eye(3)
    J[0:3, DV] = dt * np.eye(3)
    J[DV, DV] = A
    # (q ⊞ d) ⊗ r = (q ⊗ r) ⊞ (R(r)^T d): the right product rotates the body-frame tangent.
    J[DTHETA, DTHETA] = qt.rotation_matrix(r).T
    J[DW, DW] = B
    return fn, J


def mean_tolerance(ut, scale_of_x: float = 1.0) -> float:
    """Bound on the sigma-point mean's error: 1e-12, or for small alpha the float64 round-off
    (~1e-16 of ``|x|``) of 24 deviations amplified by their weight ``1 / (2 (n + lambda))``
    (3.8e4 at alpha = 1e-3), with a factor 10 of margin."""
    return max(1e-12, 0.5 / (ut.n + ut.lam) * 24 * 1e-16 * 10 * scale_of_x)
