"""Fault injectors (scenario modifiers): parsing, what each does to the estimate stream, rotor loss."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.flight import FlightSetup, fly
from almpc.flight.faults import FAULT_NAMES, FaultyPlant, split_scenario
from almpc.geometry import quaternion as qt
from almpc.systems.nominal import hover_state
from almpc.systems.vehicles import PAPER_QUADROTOR as V

from .helpers import ConstantThrust, NominalPlant


def test_faults_compose_with_disturbances_and_take_parameters():
    rest, faults = split_scenario("payload+nan_burst:t=2,steps=3+wind")
    assert rest == "payload+wind" and [f.name for f in faults] == ["nan_burst"]
    assert dict(faults[0].params) == {"t": 2.0, "steps": 3}
    assert split_scenario("rotor_loss") == ("default", split_scenario("rotor_loss")[1])
    assert str(split_scenario("rotor_loss:factor=0.5")[1][0]) == "rotor_loss:t=5,rotor=0,factor=0.5"
    for bad, message in (("nan_burst:steps=0", "steps=0"), ("rotor_loss:rotor=7", "rotor=7"),
                         ("nan_burst:speed=1", "takes"), ("dropped_estimates:p=2", "p=2"),
                         ("nan_burst:t=abc", "expected a number"), ("fire", "unknown name")):
        with pytest.raises(ValueError, match=message):
            FlightSetup(scenario=f"default+{bad}")


def _stream(fault: str, steps: int = 30, seed: int = 0) -> tuple[np.ndarray, np.ndarray, FaultyPlant]:
    """The estimates a controller would get (and the truth) with ``fault`` on a noise-free plant."""
    plant = FaultyPlant(NominalPlant(V), split_scenario(fault)[1], seed=seed)
    ctrl = ConstantThrust(1.01)  # climbing: every estimate differs from the last
    plant.reset(hover_state((0, 0, 1)))
    seen, truth = [], []
    for _ in range(steps):
        truth.append(plant.true_state)
        seen.append(plant.step(ctrl.step(plant.time, None)))
    return np.array(seen), np.array(truth), plant


def test_each_estimate_fault_does_what_it_says():
    dt = 0.01
    seen, truth, plant = _stream("nan_burst:t=0.1,steps=3")
    bad = np.flatnonzero(np.isnan(seen).any(axis=1))
    assert list(bad * dt + dt) == pytest.approx([0.1, 0.11, 0.12]) and plant.injected == 3  # seen at 0.1 s..
    seen, _, _ = _stream("zero_quaternion:t=0.1")
    assert np.all(seen[9, 6:10] == 0.0) and np.count_nonzero(np.all(seen[:, 6:10] == 0, axis=1)) == 1
    seen, _, _ = _stream("frozen_estimate:t=0.1,steps=5")
    np.testing.assert_array_equal(seen[9:14], np.tile(seen[9], (5, 1)))
    assert not np.array_equal(seen[14], seen[9])
    seen, _, _ = _stream("position_jump:t=0.1,meters=1")
    clean, _, _ = _stream("nan_estimate:t=9")
    assert np.linalg.norm(seen[9, :3] - clean[9, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(np.delete(seen, 9, axis=0), np.delete(clean, 9, axis=0))
    seen, _, _ = _stream("attitude_jump:t=0.1,degrees=30")
    assert np.degrees(qt.angle_between(seen[9, 6:10], clean[9, 6:10])) == pytest.approx(30.0, abs=1e-9)
    seen, _, _ = _stream("delay_spike:t=0.1,duration=0.05,delay=0.03")
    np.testing.assert_array_equal(seen[9:14], clean[6:11])  # three steps old while the spike lasts
    np.testing.assert_array_equal(seen[14:], clean[14:])
    a, _, _ = _stream("dropped_estimates:t=0,duration=1,p=0.3", steps=100, seed=1)
    b, _, _ = _stream("dropped_estimates:t=0,duration=1,p=0.3", steps=100, seed=1)
    lost = np.isnan(a).any(axis=1)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))  # seeded
    assert 15 <= lost.sum() <= 45  # Binomial(100, 0.3): mean 30, std 4.6


def test_rotor_loss_cuts_one_rotors_thrust_in_the_simulator():
    record = fly(FlightSetup("geometric", "ideal+rotor_loss:t=0.5,rotor=2,factor=0.5", "hover", duration=0.6))
    # rotor thrust after the motor lag vs what was sent to the motors: 1.0 before, 0.5 after the fault
    ratio = record.rotor_thrusts[:, 2] / record.u_applied[:, 2]
    assert ratio[40] == pytest.approx(1.0, rel=0.05) and ratio[-1] == pytest.approx(0.5, rel=0.05)
    assert record.counters["faults_injected"] == 1


def test_controller_faults_need_a_controller_that_has_the_part():
    with pytest.raises(ValueError, match="online learning"):
        fly(FlightSetup("nominal", "default+learner_shock", "hover", duration=0.1))
    with pytest.raises(ValueError, match="MPC controller"):
        fly(FlightSetup("geometric", "default+solver_failures", "hover", duration=0.1))


def test_every_fault_is_listed_with_defaults():
    from almpc.flight.faults import FAULTS

    assert set(FAULT_NAMES) == set(FAULTS) and all("t" in p for p in FAULTS.values())


def test_forced_solver_failures_are_counted_and_flown_through_on_the_fallback():
    record = fly(FlightSetup("static", "default+solver_failures:t=0.5,steps=10", "hover", duration=1.0))
    assert record.completed and record.counters["faults_injected"] == 10
    assert record.counters["mpc_qp_failed"] == 10 and record.counters["fallback_commands"] == 10
    assert np.all(np.isfinite(record.command)) and record.position_error.max() < 0.1


def test_a_learner_shock_is_rolled_back_by_the_guard_rails():
    record = fly(FlightSetup("static_ol", "default+learner_shock:t=0.5,scale=0.5", "circle", duration=2.0))
    assert record.completed and record.learner_finite and record.counters["faults_injected"] == 1
    assert record.counters["learner_rolled_back"] >= 1


@pytest.mark.parametrize("learner", ["sgd", "kalman"])
def test_a_learner_shock_in_hover_is_rolled_back_within_a_tenth_of_a_second(learner):
    """The paired evidence (GuardRails' CUSUM) sees the shocked layer on its first transitions: the
    flight ends 10 steps after the shock with the layer rolled back once (the mean-ratio rule alone
    needs 50 transitions), the vehicle within 2 cm of the reference."""
    record = fly(FlightSetup("adaptive", "default+learner_shock:t=0.5", "hover", duration=0.6,
                             learner=learner))
    assert record.completed and record.learner_finite and record.counters["faults_injected"] == 1
    assert record.counters["learner_rolled_back"] == 1
    assert record.position_error.max() < 0.02


def _fly_frozen(fault: str, factor: float, steps: int = 20, **guard_kw):
    """Open-loop thrusts (hover x ``factor``) on the noise-free nominal plant with ``fault``,
    through the loop with the estimate guard; returns (steps, controller, guard)."""
    from almpc.flight import loop
    from almpc.flight.faults import FaultyPlant
    from almpc.flight.guards import EstimateGuard

    from .test_loop import Recorder

    plant = FaultyPlant(NominalPlant(V), split_scenario(fault)[1])
    ctrl, guard, seen = Recorder(factor=factor), EstimateGuard(V, 0.01, **guard_kw), []
    loop.fly_steps(plant, ctrl, hover_state((0, 0, 1)), steps, guard=guard, on_step=seen.append)
    return seen, ctrl, guard


def test_a_frozen_estimate_while_moving_is_stale_untrusted_and_then_replaced():
    """frozen_estimate at 0.1 s for 5 steps on a climbing vehicle (0.01 g up: ~1 cm/s at 0.1 s): the
    controller sees the fresh value at k = 10, its repeats at k = 11..14. The first repeat is flown
    as it is (STALE, one period old), from the second (stale_hold = 2) on the nominal prediction
    replaces it; on the nominal plant that prediction is the true state to round-off. None of the
    repeats is trusted; the counters say how many and how long."""
    from almpc.flight.guards import EstimateStatus as S

    seen, ctrl, guard = _fly_frozen("frozen_estimate:t=0.1,steps=5", 1.01)
    assert [s.estimate.status for s in seen] == [S.OK] * 11 + [S.STALE] + [S.REJECTED] * 3 + [S.OK] * 5
    assert ctrl.trusted == [True] * 11 + [False] * 4 + [True] * 5
    np.testing.assert_array_equal(seen[11].estimate.x, seen[10].x_true)  # held: one period old
    for s in seen[12:15]:
        np.testing.assert_allclose(s.estimate.x, s.x_true, rtol=0, atol=1e-12)
        assert "stale" in s.estimate.reason
    c = guard.counters
    stale = (c["estimates_stale"], c["estimates_stale_replaced"], c["estimates_stale_longest_run"])
    assert stale == (4, 3, 4)
    assert c["estimates_rejected"] == 0  # stale estimates are counted apart from invalid ones
    _, ctrl, guard = _fly_frozen("frozen_estimate:t=0.1,steps=5", 1.01, stale_hold=1)
    assert guard.counters["estimates_stale_replaced"] == 4 and ctrl.trusted.count(False) == 4


def test_a_repeated_estimate_at_rest_is_not_stale():
    """At rest (exact hover thrust from a hover state: |v| stays ~1e-16 m/s) a repeated estimate is
    consistent: flown, trusted, not counted."""
    seen, ctrl, guard = _fly_frozen("frozen_estimate:t=0.1,steps=5", 1.0)
    assert np.array_equal(seen[11].x_raw, seen[10].x_raw)  # the fault did repeat it
    assert np.linalg.norm(seen[10].x_raw[3:6]) < 1e-3
    assert all(ctrl.trusted) and guard.counters["estimates_stale"] == 0


def test_repeats_before_the_estimate_first_changes_are_start_up_not_stale():
    """An estimator holds its first value until its first new measurement: repeats of a moving
    first estimate pass (OK, not counted); after the estimate has changed once, a repeat is stale."""
    from almpc.flight.guards import EstimateGuard, EstimateStatus

    guard = EstimateGuard(V, 0.01)
    moving = hover_state(np.zeros(3))
    moving[3] = 1.0  # 1 m/s along x
    later = moving.copy()
    later[0] += 0.01
    statuses = [guard.check(x).status for x in (moving, moving, moving, later, later)]
    assert statuses[:4] == [EstimateStatus.OK] * 4 and statuses[4] is EstimateStatus.STALE
    assert guard.counters["estimates_stale"] == 1


def test_stale_guard_arguments_are_checked():
    from almpc.flight.guards import EstimateGuard

    for kw, message in (({"stale_hold": 0}, "stale_hold"), ({"moving_speed": -1.0}, "moving_speed"),
                        ({"moving_speed": float("nan")}, "moving_speed")):
        with pytest.raises(ValueError, match=message):
            EstimateGuard(V, 0.01, **kw)


def test_a_frozen_estimate_on_the_circle_is_caught_and_not_learned_from():
    """frozen_estimate for 30 steps (0.3 s) at ~1 m/s on the circle, Static+OL: 29 repeats counted
    as stale (28 replaced by the prediction), the learner skips every transition that touches them,
    and the deviation stays small (without the staleness check the same flight deviates by ~1 m:
    docs/faults.md). The repeat at k = 1 (the default scenario's one-step estimate delay repeats the
    first estimate while the vehicle already moves) is start-up, not stale."""
    record = fly(FlightSetup("static_ol", "default+frozen_estimate:t=1.0,steps=30", "circle", duration=2.0))
    c = record.counters
    assert record.completed and c["faults_injected"] == 30
    stale = (c["estimates_stale"], c["estimates_stale_replaced"], c["estimates_stale_longest_run"])
    assert stale == (29, 28, 29)
    assert record.estimate_status[1] == 0 and np.all(record.estimate_status[102:130] == 2)
    assert c["learner_skipped_untrusted"] >= 29 and c["estimates_rejected"] == 0
    after = record.t >= 1.0
    assert record.position_error[after].max() < 0.2
