"""Guard rails in a real closed loop (the issue's first case) and properties of estimate validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from almpc.flight import FlightSetup, build, fly
from almpc.flight.guards import EstimateStatus, validate_estimate


class CorruptedEstimates:
    """Wraps a plant; the estimate returned by step ``k`` is ``corrupt[k](x)`` where given."""

    def __init__(self, plant, corrupt: dict):
        self._plant, self._corrupt, self._k = plant, corrupt, 0

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def reset(self, x0):
        self._k = 0
        return self._plant.reset(x0)

    def step(self, command, augment=None):
        x = self._plant.step(command, augment=augment)
        self._k += 1
        return self._corrupt[self._k](x.copy()) if self._k in self._corrupt else x


def _nan_velocity(x):
    x[3] = np.nan
    return x


def _zero_quaternion(x):
    x[6:10] = 0.0
    return x


def _fly(controller, corrupt, guard=True, duration=2.0):
    import dataclasses

    setup = FlightSetup(controller, "default", "hover", duration=duration, guard_estimates=guard)
    flight = build(setup)
    flight = dataclasses.replace(flight, plant=CorruptedEstimates(flight.plant, corrupt))
    return fly(setup, flight=flight)


@pytest.mark.parametrize("controller", ["adaptive", "static_ol"])
@pytest.mark.parametrize("fault", [_nan_velocity, _zero_quaternion], ids=["nan_velocity", "zero_quaternion"])
def test_one_bad_estimate_is_rejected_counted_and_the_learner_stays_finite(fault, controller):
    """Before: one NaN velocity estimate turned the learner's last layer into NaN for good, every
    later solve failed and Adaptive and Static+OL crashed, with nothing counted. Now the estimate is
    rejected and replaced, the learner never sees it, and the flight is as good as an undisturbed one."""
    clean = _fly(controller, {})
    record = _fly(controller, {100: fault})  # the estimate seen at t = 1 s
    assert record.completed and record.learner_finite is True
    assert record.counters["estimates_rejected"] == 1
    assert record.estimate_status[100] == EstimateStatus.REJECTED
    assert np.all(np.isfinite(record.x_est)) and np.all(np.isfinite(record.forward_error[110:]))
    assert record.position_rmse_m == pytest.approx(clean.position_rmse_m, abs=2e-3)


finite = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(p=st.lists(finite, min_size=3, max_size=3), v=st.lists(finite, min_size=3, max_size=3),
       q=st.lists(st.floats(-2, 2, allow_nan=False), min_size=4, max_size=4),
       w=st.lists(finite, min_size=3, max_size=3), tol=st.floats(0.01, 0.5))
@example(p=[0.0] * 3, v=[0.0] * 3, q=[0.0, 0.0, 1.0, 2.173e-05], w=[0.0] * 3, tol=0.5)  # norm 1 + 2.4e-10
def test_validation_keeps_rejects_or_normalises(p, v, q, w, tol):
    x = np.array([*p, *v, *q, *w])
    check = validate_estimate(x, quaternion_tolerance=tol)
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > tol:
        assert check.status is EstimateStatus.REJECTED and "quaternion norm" in check.reason
        return
    assert check.status in (EstimateStatus.OK, EstimateStatus.RENORMALISED)
    np.testing.assert_array_equal(np.delete(check.x, range(6, 10)), np.delete(x, range(6, 10)))
    if check.status is EstimateStatus.OK:  # within 1e-9 of unit norm: used exactly as given
        assert abs(norm - 1.0) <= 1e-9
        np.testing.assert_array_equal(check.x[6:10], q)
        return
    assert abs(norm - 1.0) > 1e-9
    assert np.linalg.norm(check.x[6:10]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(check.x[6:10] * norm, q, rtol=0, atol=1e-12)  # same direction


@settings(max_examples=100, deadline=None)
@given(index=st.integers(0, 12), value=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_any_non_finite_component_is_rejected(index, value):
    x = np.zeros(13)
    x[6] = 1.0
    x[index] = value
    check = validate_estimate(x)
    assert check.status is EstimateStatus.REJECTED and str(index) in check.reason
