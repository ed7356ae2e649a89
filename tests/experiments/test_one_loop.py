"""The one stepping loop (almpc.closed_loop) behind both runners: same flight through either entry
point, hook order, stop rules, logs kept on failure."""

from __future__ import annotations

import numpy as np
import pytest

from almpc import closed_loop as loop
from almpc import sim_runner as sr
from almpc.control.geometric import GeometricController
from almpc.control.references import get_reference
from almpc.experiments.closed_loop import CrashLimits, initial_state, run
from almpc.sim import RotorThrusts
from almpc.systems.vehicles import PAPER_QUADROTOR as V


class Hooked(GeometricController):
    """The geometric controller plus an ``augment`` hook (scales the thrusts by 0.97, so using it
    or not changes the flight) and an ``observe_applied_input`` that records its calls."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.observed: list[np.ndarray] = []
        self.augment_calls = 0

    def reset(self, x0):
        super().reset(x0)
        self.observed, self.augment_calls = [], 0

    def augment(self, t, x, thrusts):
        self.augment_calls += 1
        return 0.97 * np.asarray(thrusts)

    def observe_applied_input(self, thrusts):
        self.observed.append(np.array(thrusts, float))


def _setup(seed=3):
    ref = get_reference("circle", vehicle=V)
    return ref, sr.make_plant(V, "default", seed=seed), Hooked(V, ref)


def test_both_entry_points_fly_the_same_steps():
    """Same controller, plant seed, reference and x0, same hooks: bit-identical true states and
    estimates through run_closed_loop (SimLog) and run (FlightResult); the plant is noisy and
    delayed, so any difference in the step would show."""
    ref, plant, ctrl = _setup()
    x0 = initial_state(V, ref)
    log = sr.run_closed_loop(plant, ctrl, ref, duration=1.0, log=sr.SimLog(), x0=x0,
                             report_applied_input=True)
    observed_sim = np.array(ctrl.observed)
    ref, plant, ctrl = _setup()
    r = run(ctrl, plant, ref, 1.0, x0=x0)
    assert len(log) == len(r.t) == 100 and not r.crashed
    np.testing.assert_array_equal(log.column("t"), r.t)
    np.testing.assert_array_equal(log.block(""), r.x_true)
    np.testing.assert_array_equal(log.block("est_"), r.x_est)
    np.testing.assert_array_equal(log.block("ref_"), r.x_des)
    np.testing.assert_array_equal(observed_sim, np.array(ctrl.observed))
    # the hook gets exactly the thrusts the plant sent to the motors during each step
    applied = np.column_stack([log.column(f"applied{i}") for i in range(4)])
    np.testing.assert_array_equal(np.array(ctrl.observed), applied)
    assert ctrl.augment_calls > 0
    # the documented difference in when rotor thrusts are logged: after (sim) vs before (run) the step
    rotor = np.column_stack([log.column(f"rotor{i}") for i in range(4)])
    np.testing.assert_array_equal(rotor[:-1], r.rotor_thrusts[1:])


def test_sim_runner_uses_the_controllers_augment_but_reports_no_applied_input():
    """``almpc sim``'s runner: the controller's augment (e.g. nominal_l1's L1) as in ``almpc fly``,
    but no applied-input report unless asked (documented)."""
    ref, plant, ctrl = _setup()
    sr.run_closed_loop(plant, ctrl, ref, duration=0.2, log=sr.SimLog())
    assert ctrl.observed == [] and ctrl.augment_calls > 0
    ref, plant, ctrl = _setup()
    run(ctrl, plant, ref, 0.2)
    assert len(ctrl.observed) == 20 and ctrl.augment_calls > 0


class Recorder:
    """Open-loop thrusts; records the order of the loop's calls."""

    def __init__(self, factor=1.0, fail_at=None):
        self.factor, self.fail_at, self.events = factor, fail_at, []

    def reset(self, x0):
        self.events.append(("reset",))

    def step(self, t, x_est):
        self.events.append(("step", t))
        if self.fail_at is not None and len([e for e in self.events if e[0] == "step"]) > self.fail_at:
            raise RuntimeError("controller failure")
        return RotorThrusts(np.full(4, self.factor * V.hover_thrust))

    def observe_applied_input(self, thrusts):
        self.events.append(("observe",))


def test_step_order_and_progress():
    plant = sr.NominalPlant(V)
    ctrl = Recorder()
    events = ctrl.events

    def sink(name):
        return lambda s: events.append((name, s.k, s.t))

    out = loop.fly_steps(plant, ctrl, sr.initial_state(get_reference("hover", vehicle=V)), 3,
                         on_command=sink("on_command"), on_step=sink("on_step"),
                         progress=lambda k, n: events.append(("progress", k, n)))
    assert out == loop.Outcome(3, "")
    dt = plant.control_dt
    expected = [("reset",)]
    for k in range(3):
        expected += [("step", k * dt), ("on_command", k, k * dt), ("observe",), ("on_step", k, k * dt),
                     ("progress", k, 3)]
    assert events == expected


def test_stop_rules_end_the_run_after_the_step_without_progress():
    ref = get_reference("hover", vehicle=V, altitude=0.5)
    seen = []
    # (nearly) free fall from 0.5 m (thrust_min): contact after about sqrt(2 * 0.5 / g) = 0.32 s
    out = loop.fly_steps(sr.NominalPlant(V), Recorder(factor=0.0), sr.initial_state(ref), 100,
                         on_step=lambda s: seen.append(s.k))
    assert out == loop.Outcome(100, "") and seen == list(range(100))  # no rule: all steps
    plant = sr.NominalPlant(V)
    progress = []
    out = loop.fly_steps(plant, Recorder(factor=0.0), sr.initial_state(ref), 100,
                         stop=loop.stop_on_ground_contact(plant), progress=lambda k, n: progress.append(k))
    n = out.steps
    assert out.stop_reason == "ground contact" and 32 <= n <= 36
    assert progress == list(range(n - 1)) and plant.true_state[2] < 0.0
    # both runners on that fall: the sim log keeps the stopping step, run reports a crash
    log = sr.run_closed_loop(sr.NominalPlant(V), Recorder(factor=0.0), ref, duration=1.0, log=sr.SimLog())
    r = run(Recorder(factor=0.0), sr.NominalPlant(V), ref, 1.0)
    assert len(log) == len(r.t) == n and r.crash_reason == "ground contact"
    assert log.column("pz")[-1] >= 0.0  # the stopping step started above the ground
    np.testing.assert_array_equal(log.block(""), r.x_true)


def test_crash_rule_checks_distance_against_the_next_desired_state():
    ref = get_reference("hover", vehicle=V)
    plant = sr.NominalPlant(V)
    x_des = np.tile(sr.initial_state(ref), (200, 1))
    out = loop.fly_steps(plant, Recorder(factor=1.5), sr.initial_state(ref), 200,
                         stop=loop.stop_on_crash(plant, x_des, CrashLimits(max_position_error=0.5)))
    assert "from the reference" in out.stop_reason
    assert 0.5 < np.linalg.norm(plant.true_state[:3] - x_des[0, :3]) < 0.55


def test_a_failure_propagates_after_the_sinks_saw_every_earlier_step():
    seen = []
    ref = get_reference("hover", vehicle=V)
    with pytest.raises(RuntimeError, match="controller failure"):
        loop.fly_steps(sr.NominalPlant(V), Recorder(fail_at=5), sr.initial_state(ref), 10,
                       on_step=lambda s: seen.append(s.k))
    assert seen == [0, 1, 2, 3, 4]


def test_explicit_augment_overrides_the_controllers():
    ref, plant, ctrl = _setup()
    calls = []

    def other(t, x, thrusts):
        calls.append(t)
        return thrusts

    loop.fly_steps(plant, ctrl, initial_state(V, ref), 2, augment=other)
    assert calls and ctrl.augment_calls == 0
    ref, plant, ctrl = _setup()
    loop.fly_steps(plant, ctrl, initial_state(V, ref), 2, augment=None)
    assert ctrl.augment_calls == 0
