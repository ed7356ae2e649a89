"""How far ordinary flights stay from the learner's guard-rail thresholds, and what the guard costs.

Not part of the package or the tests (docs/active_learning.md, "Guard rails", quotes its output)::

    PYTHONPATH=src python benchmarks/guard_rail_margins.py                 # the 7 flights of the docs
    PYTHONPATH=src python benchmarks/guard_rail_margins.py --timing-only

Each flight is flown twice (guard rails on, off) with the same seed; it prints the largest ratio of
each guard's statistic to its threshold's scale, the non-zero counters, and the largest difference
between the two true-state trajectories (0 when no guard fired).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from almpc.control.controllers import ActiveLearningOptions, estimate_std_of, make_controller
from almpc.flight.setup import initial_state
from almpc.learning import online
from almpc.models import shipped_model
from almpc.sim import Plant, get_scenario
from almpc.systems.vehicles import get_vehicle
from almpc.trajectories import get_reference

FLIGHTS = [  # controller, scenario, learner, reference, vehicle
    ("adaptive", "default", "sgd", "circle", "paper250"),
    ("adaptive", "payload", "sgd", "circle", "paper250"),
    ("static_ol", "payload", "rls", "circle", "paper250"),
    ("adaptive", "wind_gust", "sgd", "lemniscate", "paper250"),
    ("adaptive", "mixed_props", "sgd", "circle", "paper250"),
    ("adaptive", "ideal", "sgd", "circle", "paper250"),
    ("adaptive", "default", "sgd", "circle", "crazyflie"),
]


class Probe:
    """Records each guard statistic by wrapping the guard's two decisions (the learner is unchanged)."""

    def __init__(self):
        self.outlier, self.error, self.divergence = [], [], []
        plausible, record = online._Guard.plausible, online._Guard.record

        def probe_plausible(guard, err_ref):
            if guard.accepted >= guard.rails.warmup:
                self.outlier.append(err_ref / max(guard.scale, 1e-300))
            self.error.append(err_ref)
            return plausible(guard, err_ref)

        def probe_record(guard, err, err_ref, err_off):
            diverged = record(guard, err, err_ref, err_off)
            self.divergence.append(guard.mean_err / max(guard.mean_ref, 1e-300))
            return diverged

        online._Guard.plausible, online._Guard.record = probe_plausible, probe_record


def fly(controller, scenario_name, learner, reference, vehicle_name, guard_rails, duration, seed):
    vehicle = get_vehicle(vehicle_name)
    scenario = get_scenario(scenario_name, seed=seed, vehicle=vehicle)
    ref = get_reference(reference, vehicle=vehicle)
    delay = scenario.estimate_delay_steps + scenario.command_delay_steps
    options = ActiveLearningOptions(learner=learner, guard_rails=guard_rails, input_delay_steps=delay,
                                    estimate_std=estimate_std_of(scenario))
    model = shipped_model(vehicle_name, "discrete")
    c = make_controller(controller, vehicle, ref, model=model, options=options)
    plant = Plant(vehicle, scenario, control_dt=0.01)
    x_est = plant.reset(initial_state(vehicle, ref))
    c.reset(x_est)
    states = []
    for _ in range(int(round(duration / 0.01))):
        x_est = plant.step(c.step(float(plant.time), x_est))
        c.observe_applied_input(plant.info["commanded_thrusts"])
        states.append(np.array(plant.true_state, float))
    return np.array(states), c.counters


def margins(duration: float, seed: int) -> None:
    rails = online.GuardRails()
    print(f"bounds: outlier factor {rails.outlier_factor:g}, max forward error {rails.max_forward_error:g}, "
          f"divergence factor {rails.divergence_factor:g}")
    for flight in FLIGHTS:
        probe = Probe()
        on, counters = fly(*flight, True, duration, seed)
        off, _ = fly(*flight, False, duration, seed)
        diff = np.max(np.abs(on - off)) if on.shape == off.shape else float("nan")
        fired = {k: v for k, v in counters.items() if v and k != "mpc_success"}
        print(f"{' '.join(flight):45s} e_ref/scale {max(probe.outlier):7.3g}  e_ref {max(probe.error):7.3g}  "
              f"mean(e)/mean(e_ref) {max(probe.divergence):5.3g}  max|dx| on-off {diff:.3g}  {fired}",
              flush=True)


def best_us(functions, n=200, reps=40) -> list[float]:
    """Best per-call time [us] of each function over ``reps`` interleaved blocks of ``n`` calls."""
    best = [float("inf")] * len(functions)
    for _ in range(reps):
        for i, f in enumerate(functions):
            t0 = time.perf_counter()
            for k in range(n):
                f(k)
            best[i] = min(best[i], (time.perf_counter() - t0) / n * 1e6)
    return best


def timing() -> None:
    from almpc.uncertainty.compiled import FastModelUT
    from almpc.uncertainty.unscented import UnscentedTransform

    vehicle = get_vehicle("paper250")
    model = shipped_model("paper250", "discrete")
    fast = FastModelUT(model, UnscentedTransform())
    ref = get_reference("hover", vehicle=vehicle)
    x = initial_state(vehicle, ref)
    rng = np.random.default_rng(0)
    u = np.full(4, vehicle.hover_thrust)
    X = [x + rng.normal(size=13) * np.r_[[1e-3] * 6, [0.0] * 4, [1e-2] * 3] for _ in range(2001)]
    W, b = model.last_layer
    phi, pred = fast.features_and_step(X[0], u, W, b)
    pieces = {"screen": lambda k: online._screen_compiled(X[k], u, X[k + 1], 0.1),
              "reference prediction": lambda k: fast.step_from_features(X[k], phi, W, b),
              "finite layer": lambda k: online._finite_pair(W, b),
              "forward error": lambda k: online._transition_error_compiled(X[k], pred)}
    for f in pieces.values():
        f(0)
    times = best_us(list(pieces.values()))
    print("guard pieces [us]:", {k: round(v, 2) for k, v in zip(pieces, times, strict=True)})
    learners = [online.SGDLastLayer(model, forward=fast.features_and_step, output=fast.step_from_features,
                                    compiled=True, guard=g) for g in (None, online.GuardRails())]
    for learner in learners:
        learner.observe(X[0], u, X[1])
    t = best_us([lambda k, lr=lr: lr.observe(X[k], u, X[k + 1]) for lr in learners])
    print(f"SGD observe [us]: raw {t[0]:.1f}, guarded {t[1]:.1f}")
    controllers = []
    for guard_rails in (False, True):
        options = ActiveLearningOptions(guard_rails=guard_rails)
        c = make_controller("adaptive", vehicle, ref, model=model, options=options)
        c.reset(x)
        for k in range(50):
            c.step(0.01 * k, X[k])
        controllers.append(c)
    steps = [50, 50]

    def stepper(i):
        def step(k):
            steps[i] += 1
            controllers[i].step(0.01 * steps[i], X[steps[i] % 2000])
        return step

    t = best_us([stepper(0), stepper(1)], n=50, reps=20)
    print(f"Adaptive step [us]: raw {t[0]:.0f}, guarded {t[1]:.0f};  counters "
          f"{best_us([lambda k: controllers[1].counters])[0]:.2f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=6.0, help="seconds per flight (default 6)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--timing-only", action="store_true")
    args = parser.parse_args()
    with threadpool_limits(1):
        if not args.timing_only:
            margins(args.duration, args.seed)
        timing()


if __name__ == "__main__":
    main()
