"""Tables VII-IX: crash cells per loop and resume, with a monkeypatched fly (no flights)."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.experiments import paper
from almpc.experiments.pool import map_cells
from almpc.flight.record import _ARRAYS, FlightRecord
from almpc.trajectories import get_reference

REF = get_reference("ellipse")
RAMP, PERIOD = float(REF.ramp_time), float(REF.period)


def _fake_fly(calls):
    """A flight whose position error is ``lr`` [m]; B = 1 crashes in loop 1 at lr 0.2 and in loop 2
    at lr 2e-3."""

    def fly(setup, model=None, **kw):
        calls.append((setup.batch_size, setup.lr))
        dt, steps = setup.control_dt, int(round(setup.duration / setup.control_dt))
        crash_at = {(1, 0.2): RAMP + 0.5 * PERIOD, (1, 2e-3): RAMP + 1.5 * PERIOD}.get(
            (setup.batch_size, setup.lr))
        n = steps if crash_at is None else int(round(crash_at / dt))
        arrays = {k: np.zeros((n, w)) if w else np.zeros(n) for k, w in _ARRAYS.items()}
        arrays["t"] = np.arange(n) * dt
        arrays["x_true"][:, 0] = setup.lr  # error lr along x
        arrays["estimate_status"] = arrays["estimate_status"].astype(np.int8)
        return FlightRecord(**arrays, timings={"total": np.full(n, 1e-3)}, extras={},
                            status="completed" if crash_at is None else "crashed",
                            crash_reason="" if crash_at is None else "test", crash_time_s=crash_at,
                            controller=setup.controller, scenario=setup.scenario, reference=setup.reference,
                            control_dt=dt, meta=setup.as_dict())

    return fly


def test_grid_has_crash_cells_per_loop_and_resumes_without_flying_again(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(paper, "fly", _fake_fly(calls))
    params = {"batch_sizes": (1, 10), "learning_rates": (2e-1, 2e-3), "loops": (1, 2)}
    cfg = paper.ExperimentConfig(out=str(tmp_path), seeds=1, params=params)
    rows, md = paper.run_experiment("hyperparams", cfg)
    assert len(calls) == 4 and len(list((tmp_path / "flights").rglob("*.npz"))) == 4  # one kept per cell
    cells = {(r["batch_size"], r["lr"]): r for r in rows}
    assert cells[(10, 2e-3)]["rmse_loop_1_m"] == pytest.approx(2e-3, rel=1e-12)
    grids = paper.hyperparam_grids(rows)
    loop1, loop2 = grids.split("**RMSE [m] of loop 2**")
    assert "| 1 | crash / crash | 0.00 / crash |" in loop1  # ours / paper; B=1 lr=2e-3 flew loop 1
    assert "| 1 | crash | crash |" in loop2 and "paper" not in loop2  # the paper has no loop-2 table
    assert "| 10 | 0.20 / 1.22 | 0.00 / 0.19 |" in loop1
    assert "cells with a crash: 1 of 4 (paper: 2)" in loop1 and "cells with a crash: 2 of 4" in loop2
    assert "crash" in md.read_text()
    # resume: every cell read back, nothing flown, the same rows
    again, _ = paper.run_experiment("hyperparams", paper.ExperimentConfig(out=str(tmp_path), seeds=1,
                                                                           params=params, resume=True))
    assert len(calls) == 4
    assert paper.hyperparam_grids(again) == grids
    # a different grid value is a different setup: flown, not read back
    paper.run_hyperparams(paper.ExperimentConfig(out=str(tmp_path), seeds=1, resume=True),
                          batch_sizes=(10,), learning_rates=(2e-5,), loops=(1,))
    assert calls[-1] == (10, 2e-5) and len(calls) == 5


def test_grid_arguments_are_checked():
    cfg = paper.ExperimentConfig(seeds=1)
    for kw, message in (({"batch_sizes": (0,)}, "batch_sizes"), ({"learning_rates": (-1.0,)}, "lrs"),
                        ({"loops": (0,)}, "loops")):
        with pytest.raises(ValueError, match=message):
            paper.run_hyperparams(cfg, **kw)


def _square(x):
    return x * x


def test_pool_keeps_the_order_over_processes():
    assert map_cells(range(7), workers=2, fn=_square) == [x * x for x in range(7)]
    with pytest.raises(ValueError, match="workers"):
        map_cells([1], workers=0, fn=_square)


def test_cli_flags_reach_the_experiment_and_wrong_ones_are_refused():
    from almpc.cli import build_parser
    from almpc.cli.experiment import experiment_params

    def params(*argv):
        return experiment_params(build_parser().parse_args(["experiment", *argv]))

    assert params("hyperparams", "--loops", "1,25,50", "--batch-sizes", "1,10", "--lrs", "2e-1,2e-7",
                  "--workers", "2") == (None, {"loops": (1, 25, 50), "batch_sizes": (1, 10),
                                               "learning_rates": (0.2, 2e-7), "workers": 2})
    assert params("loops", "--loops", "3") == (3, {})
    assert params("faults", "--faults", "nan_burst,rotor_loss:t=4,factor=0.6,lr_shock", "--references",
                  "hover") == (None, {"faults": ("nan_burst", "rotor_loss:t=4,factor=0.6", "lr_shock"),
                                      "references": ("hover",)})
    assert params("soak", "--minutes", "30") == (None, {"minutes": 30.0})
    for argv, message in ((("payload", "--lrs", "1e-3"), "--lrs: only for hyperparams"),
                          (("loops", "--loops", "1,2"), "takes one integer"),
                          (("hyperparams", "--batch-sizes", "a"), "--batch-sizes: expected")):
        with pytest.raises(ValueError, match=message):
            params(*argv)


@pytest.mark.parametrize("learner", ["kalman", "rls"])
def test_the_grid_refuses_a_learner_without_a_learning_rate(tmp_path, learner):
    cfg = paper.ExperimentConfig(out=str(tmp_path), duration=0.1, seeds=1, learner=learner)
    with pytest.raises(ValueError, match=f"--learner: the hyperparams grid varies the sgd .*{learner}"):
        paper.run_hyperparams(cfg, batch_sizes=(1,), learning_rates=(1e-3,), loops=(1,))
