"""Guard rails of the learned controllers and the MPC: a NaN estimate, an untrusted estimate and a
model with NaN weights are counted and never reach the learner's layer or HPIPM; guard_rails=False
is today's raw learner bit for bit (a golden run recorded before guard rails existed)."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.control.controllers import (
    CONTROLLER_COUNTERS,
    ActiveLearningOptions,
    estimate_std_of,
    make_controller,
)
from almpc.control.mpc.controller import MPC_COUNTERS
from almpc.flight.setup import initial_state
from almpc.models.factory import random_discrete_mlp
from almpc.systems.vehicles import PAPER_QUADROTOR

from .raw_learner_run import GOLDEN, NAN_STEP, RUNS, raw_run

pytestmark = pytest.mark.usefixtures("single_blas_thread")


def nonzero(counters: dict) -> dict:
    """The counts that are not 0, ``learner_extrapolated_updates`` (an event of the Kalman filter,
    not a failure) left out."""
    return {k: v for k, v in counters.items() if v and k != "learner_extrapolated_updates"}


@pytest.mark.parametrize("key", list(RUNS))
def test_guard_rails_off_reproduces_the_recorded_raw_learner(key):
    """The run recorded at 62c02bd (before guard rails): commands, forward errors, final layer (NaN)."""
    name, opts = RUNS[key]
    golden = np.load(GOLDEN)
    run = raw_run(name, opts, guard_rails=False)
    for field, value in run.items():
        # the same machine reproduces it bit for bit; 1e-12 leaves room for another BLAS
        np.testing.assert_allclose(value, golden[f"{key}/{field}"], rtol=1e-12, atol=1e-15, err_msg=field)
    assert np.isnan(run["b"]).all()  # the raw learner takes the NaN for good


@pytest.mark.parametrize("key", list(RUNS))
def test_guard_rails_on_skip_the_nan_estimate_and_count_it(key):
    name, opts = RUNS[key]
    golden = np.load(GOLDEN)
    run = raw_run(name, opts)
    assert all(np.all(np.isfinite(run[field])) for field in ("commands", "W", "b"))
    # identical up to the NaN estimate; it ends one transition and starts the next (lag 1): both skipped
    np.testing.assert_allclose(run["commands"][:NAN_STEP], golden[f"{key}/commands"][:NAN_STEP], rtol=1e-12)
    assert np.isnan(run["forward_error"][[0, NAN_STEP, NAN_STEP + 1]]).all()
    assert np.isfinite(np.delete(run["forward_error"], [0, NAN_STEP, NAN_STEP + 1])).all()


def run_counters(name, model, ref, steps, bad_step=None, trusted_step=None, **options):
    c = make_controller(name, PAPER_QUADROTOR, ref, model=model, options=ActiveLearningOptions(**options))
    x = initial_state(PAPER_QUADROTOR, ref)
    c.reset(x)
    assert set(c.counters) == set(CONTROLLER_COUNTERS) and not nonzero(c.counters)
    rng = np.random.default_rng(3)
    for k in range(steps):
        xk = x + rng.normal(size=13) * np.r_[[1e-3] * 6, [0.0] * 4, [1e-2] * 3]
        if k == bad_step:
            xk[3] = np.nan
        cmd = c.step(0.01 * k, xk, trusted=k != trusted_step)
        assert np.isfinite(cmd.thrust) and np.all(np.isfinite(cmd.body_rates))
        if k == trusted_step:  # the MPC flies from the untrusted estimate
            np.testing.assert_array_equal(c.diagnostics["X"][0], xk)
            assert np.isnan(c.diagnostics["forward_error"]) == c.options.guard_rails
    return c


@pytest.mark.parametrize("name", ["adaptive", "static_ol"])
def test_counters_of_a_nan_estimate(name, model, ref):
    c = run_counters(name, model, ref, 12, bad_step=5)
    assert nonzero(c.counters) == {"mpc_success": 11, "mpc_nonfinite_input": 1, "fallback_commands": 1,
                                   "learner_skipped_nonfinite": 2}
    c.reset(None)
    assert not nonzero(c.counters)


@pytest.mark.parametrize("learner", ["sgd", "rls"])
def test_an_untrusted_estimate_is_flown_from_but_not_learned_from(learner, model, ref):
    c = run_counters("adaptive", model, ref, 10, trusted_step=4, learner=learner)
    assert nonzero(c.counters) == {"mpc_success": 10, "learner_skipped_untrusted": 2}
    raw = run_counters("adaptive", model, ref, 10, trusted_step=4, learner=learner, guard_rails=False)
    assert nonzero(raw.counters) == {"mpc_success": 10}  # raw: trusted ignored, nothing counted


@pytest.mark.parametrize("where", ["hidden", "last"])
@pytest.mark.parametrize("name", ["static", "adaptive"])
def test_a_model_with_nan_weights_fails_every_solve_with_its_own_status(name, where, ref):
    bad = random_discrete_mlp(np.random.default_rng(0), hidden_sizes=(16, 16), last_scale=0.1)
    (bad.weights[0] if where == "hidden" else bad.weights[-1])[0, 0] = np.nan
    steps = 6
    c = run_counters(name, bad, ref, steps)
    expected = {"mpc_nonfinite_input": steps, "fallback_commands": steps}
    if name == "adaptive":  # every transition after the first: the model predicts NaN
        expected["learner_skipped_nonfinite"] = steps - 1
    assert nonzero(c.counters) == expected
    # the fallback: hover thrust per rotor (no plan, the hover reference), the reference's rates (0)
    res = c.diagnostics["result"]
    np.testing.assert_allclose(res.u0, PAPER_QUADROTOR.hover_thrust, rtol=1e-12)
    assert np.all(np.isfinite(c.diagnostics["u0"]))


def test_nominal_accepts_trusted_and_counts_its_solves(ref):
    c = make_controller("nominal", PAPER_QUADROTOR, ref)
    x = initial_state(PAPER_QUADROTOR, ref)
    c.reset(x)
    assert set(c.counters) == set(MPC_COUNTERS)
    c.step(0.0, x, trusted=False)
    bad = x.copy()
    bad[6:10] = np.nan
    cmd = c.step(0.01, bad)
    assert np.isfinite(cmd.thrust)
    assert nonzero(c.counters) == {"mpc_success": 1, "mpc_nonfinite_input": 1, "fallback_commands": 1}


# --- closed loop: the simulator, the shipped model ------------------------------------------------

def fly(guard_rails: bool, duration: float, nan_at: float | None = None, scenario_name: str = "default"):
    """A seeded flight of Adaptive on the circle: (position errors (n,) [m], commands (n, 4), controller)."""
    from almpc.models import shipped_model
    from almpc.sim import Plant, get_scenario
    from almpc.trajectories import get_reference

    scenario = get_scenario(scenario_name, seed=2, vehicle=PAPER_QUADROTOR)
    ref = get_reference("circle", vehicle=PAPER_QUADROTOR)
    delay = scenario.estimate_delay_steps + scenario.command_delay_steps
    options = ActiveLearningOptions(guard_rails=guard_rails, estimate_std=estimate_std_of(scenario),
                                    input_delay_steps=delay)
    c = make_controller("adaptive", PAPER_QUADROTOR, ref, model=shipped_model("paper250", "discrete"),
                        options=options)
    plant = Plant(PAPER_QUADROTOR, scenario, control_dt=0.01)
    x_est = plant.reset(initial_state(PAPER_QUADROTOR, ref))
    c.reset(x_est)
    errors, commands = [], []
    for k in range(int(round(duration / 0.01))):
        if nan_at is not None and k == int(round(nan_at / 0.01)):
            x_est = x_est.copy()
            x_est[3:6] = np.nan  # a NaN velocity estimate reaches the controller
        cmd = c.step(float(plant.time), x_est)
        commands.append([float(cmd.thrust), *cmd.body_rates])
        errors.append(np.linalg.norm(plant.true_state[:3] - c.diagnostics["x_des"][0, :3]))
        x_est = plant.step(cmd)
        c.observe_applied_input(plant.info["commanded_thrusts"])
    return np.array(errors), np.array(commands), c


def test_closed_loop_nan_estimate_at_1s_adaptive_stays_finite_and_flies_on():
    errors, commands, c = fly(True, 2.0, nan_at=1.0)
    assert np.all(np.isfinite(commands)) and all(np.all(np.isfinite(a)) for a in c.learner.last_layer)
    assert np.max(errors) < 0.1  # flies on (the same flight without the NaN: 0.039 m; with it: 0.039 m)
    counts = nonzero(c.counters)
    assert counts["mpc_nonfinite_input"] == 1 and counts["fallback_commands"] == 1
    assert counts["learner_skipped_nonfinite"] == 2 and counts["mpc_success"] == len(errors) - 1
    # without guard rails the same flight keeps a NaN last layer and falls back from then on
    _, _, raw = fly(False, 2.0, nan_at=1.0)
    assert np.isnan(raw.learner.last_layer[1]).all()
    # every one of the 100 steps from 1 s on falls back
    assert raw.counters["mpc_nonfinite_input"] == raw.counters["fallback_commands"] == 100


def test_guard_rails_change_nothing_on_an_ordinary_flight():
    """No guard fires on a clean flight, so the loop is the same to round-off (here: exactly)."""
    on, cmd_on, c = fly(True, 1.5, scenario_name="payload")
    off, cmd_off, _ = fly(False, 1.5, scenario_name="payload")
    assert not nonzero({k: v for k, v in c.counters.items() if k != "mpc_success"})
    np.testing.assert_allclose(on, off, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cmd_on, cmd_off, rtol=0, atol=1e-9)
