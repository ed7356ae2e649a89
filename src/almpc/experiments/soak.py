"""``almpc experiment soak``: Adaptive for many simulated minutes on the many-loop scenario (the
Warped Ellipse of Fig. 5, default scenario) with a random fault every ~20 s.

The faults (drawn with the flight's seed from :data:`SOAK_FAULTS`, at ``20 s x i`` +- 5 s) are
composed into the scenario (``default+nan_burst:t=18.3+...``), so the flight is one ordinary
``almpc.flight`` flight. It is flown with a light sink instead of the full :class:`FlightRecord`
(which keeps every step, and would grow the memory being measured): per simulated minute
(:class:`SoakMeter`) the control-step wall time and the process's CPU time per step (median, p99
[ms]: from one step's start to the next), the process's resident memory at the minute's end [MB],
the position RMSE [m], whether the learner's last layer was finite at every check (every 100
steps), the faults injected and the failure counters. Each minute is appended to
``<out>/soak_s<seed>.jsonl`` as it ends; the plot of the three over time is ``<out>/soak_s<seed>.png``.

``rotor_loss`` is left out of the draw: it is permanent and compounds (the next one scales the
same rotor again), so after a few the vehicle has no thrust margin left; the fault experiment
covers it.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np

from almpc.flight.faults import FAULT_NAMES
from almpc.flight.setup import learner_finite

SOAK_FAULTS = tuple(f for f in FAULT_NAMES if f != "rotor_loss")
SOAK_REFERENCE = "warped_ellipse"
FAULT_EVERY_S = 20.0
LEARNER_CHECK_STEPS = 100
# "flat": from the second minute (the first holds the warm-up) to the last, the median step time
# grows by less than this fraction and the memory by less than this many MB per minute. The step
# time judged is the process's CPU time per step: on a shared machine the wall time per step follows
# the other jobs' load (1.0-25.6 ms medians in one 30-minute soak), while a leak or a growing buffer
# grows the CPU time too. The wall time is reported beside it.
FLAT_TIME_GROWTH = 0.2
FLAT_MEMORY_MB_PER_MIN = 1.0
# The step time is judged from this many flown periods after the warm-up one, else "too short": the
# work of a period depends on its faults (fallback commands skip the MPC), so two or three short
# periods compare their faults, not a growth (the reproduce report's quick soak: three 10 s periods).
FLAT_TIME_MIN_PERIODS = 5


def fault_schedule(seed: int, duration_s: float, every: float = FAULT_EVERY_S, faults=SOAK_FAULTS) -> list:
    """``[(t [s], fault name), ...]``: one fault near every ``every`` seconds (uniform jitter of
    +- every/4), none in the last 5 s; seeded."""
    if not every > 0:
        raise ValueError(f"fault_every: expected > 0 s, got {every}")
    if not faults:
        raise ValueError("faults: expected at least one fault name")
    rng = np.random.default_rng((int(seed), 7919))
    out, i = [], 1
    while every * i + every / 4 < duration_s - 5.0:
        t = every * i + rng.uniform(-every / 4, every / 4)
        out.append((round(float(t), 2), str(faults[rng.integers(len(faults))])))
        i += 1
    return out


def schedule_scenario(schedule) -> str:
    return "+".join(["default"] + [f"{name}:t={t:g}" for t, name in schedule])


def rss_mb() -> float:
    """The process's resident memory [MB] now (Linux /proc; elsewhere the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def _median_p99(prefix: str, values_ms: np.ndarray) -> dict[str, float]:
    """``{prefix}_median`` and ``{prefix}_p99`` of the step times [ms]; NaN for a minute with none."""
    if not values_ms.size:
        return {f"{prefix}_median": math.nan, f"{prefix}_p99": math.nan}
    return {f"{prefix}_median": float(np.median(values_ms)),
            f"{prefix}_p99": float(np.percentile(values_ms, 99))}


class SoakMeter:
    """Loop sink: per-minute statistics of a long flight in O(steps per minute) memory.

    ``x_des`` ``(steps, 13)`` the planned states; ``controller`` (its ``learner`` is checked every
    ``check_every`` steps, its ``counters`` read at each minute's end); ``schedule`` the faults;
    ``sink(row)`` gets every finished minute; ``counters()`` the flight's cumulative counters (default:
    the controller's); ``clock`` (wall [s]), ``cpu_clock`` (the process's CPU time [s]) and ``memory``
    are injectable for tests.
    """

    def __init__(self, x_des, controller, control_dt: float, schedule=(), *, minute_s: float = 60.0,
                 check_every: int = LEARNER_CHECK_STEPS, sink=None, clock=time.perf_counter,
                 cpu_clock=time.process_time, memory=rss_mb, counters=None):
        self._x_des, self._controller, self._dt = x_des, controller, float(control_dt)
        self._per_minute = int(round(minute_s / self._dt))
        self._schedule, self._check_every, self._sink = list(schedule), int(check_every), sink
        self._clock, self._cpu_clock, self._memory = clock, cpu_clock, memory
        self._counters = counters or (lambda: dict(getattr(controller, "counters", None) or {}))
        self.rows: list[dict] = []
        self._last = self._last_cpu = None
        self._reset_minute()

    def _reset_minute(self):
        self._times, self._cpu_times, self._errors, self._finite = [], [], [], True

    def __call__(self, step) -> None:
        now, cpu = self._clock(), self._cpu_clock()
        if self._last is not None:
            self._times.append(now - self._last)
            self._cpu_times.append(cpu - self._last_cpu)
        self._last, self._last_cpu = now, cpu
        self._errors.append(float(np.linalg.norm(step.x_true[:3] - self._x_des[step.k][:3])))
        if (step.k + 1) % self._check_every == 0:
            self._finite &= learner_finite(self._controller) is not False
        if (step.k + 1) % self._per_minute == 0:
            self.close_minute()

    def close_minute(self, crash_reason: str = "") -> None:
        """End the current minute (at its end, or early at a crash)."""
        if not self._errors and not crash_reason:
            return
        from almpc.experiments.paper import counter_columns

        m = len(self.rows)
        t0, t1 = m * self._per_minute * self._dt, (m + 1) * self._per_minute * self._dt
        t1 = t1 if not crash_reason else t0 + len(self._errors) * self._dt
        ms, cpu_ms = np.asarray(self._times, float) * 1e3, np.asarray(self._cpu_times, float) * 1e3
        err = np.asarray(self._errors, float)
        self._finite &= learner_finite(self._controller) is not False
        counters = self._counters()
        row = {"variant": f"minute_{m + 1}", "controller": "adaptive", "minute": m + 1,
               **_median_p99("step_ms", ms), **_median_p99("step_cpu_ms", cpu_ms),
               "rss_mb": float(self._memory()),
               "position_rmse_m": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
               "crashed": bool(crash_reason), "crash_reason": crash_reason,
               "status": "crashed" if crash_reason else "completed", "learner_finite": bool(self._finite),
               # a string (not a list): tables average lists over seeds
               "faults": " ".join(f"{name}@{t:g}" for t, name in self._schedule if t0 <= t < t1),
               **{f"count_{k[2:]}": v for k, v in counter_columns(counters).items()}}  # cumulative
        self.rows.append(row)
        if self._sink is not None:
            self._sink(row)
        self._reset_minute()


def soak_faults(learner: str, faults=None) -> tuple[str, ...]:
    """The fault names a soak with ``learner`` draws from: ``faults``, by default :data:`SOAK_FAULTS`
    less those the learner cannot take (``experiments.faults.faults_for``: ``lr_shock`` is SGD's)."""
    from almpc.experiments.faults import faults_for

    if faults is not None:
        return faults_for(learner, faults)
    return tuple(f for f in faults_for(learner) if f in SOAK_FAULTS)


def run_soak(cfg, minutes: float = 3.0, fault_every: float = FAULT_EVERY_S, faults=None,
             reference: str = SOAK_REFERENCE, plot: bool = True, minute_s: float = 60.0) -> list[dict]:
    """Fly the soak (``cfg.seed``, ``cfg.options``, ``cfg.guard``); one row per simulated minute
    (minutes after a crash: ``status`` "crashed" and NaN numbers, so seeds stay aligned; a last
    partial minute is a row of its own). ``minute_s``: the statistics' period [s] (tests: shorter).
    ``faults``: the names drawn from (default :data:`SOAK_FAULTS` less those the learner cannot take,
    ``experiments.faults.faults_for``)."""
    import dataclasses
    import json

    from almpc.experiments.paper import PAPER_LEARNER
    from almpc.flight import FlightSetup
    from almpc.flight.record import json_safe
    from almpc.flight.setup import build, flight_counters, fly
    from almpc.trajectories import FlatnessPlanner

    if not (math.isfinite(minutes) and minutes > 0):
        raise ValueError(f"minutes: expected > 0, got {minutes}")
    duration = 60.0 * minutes
    learner = cfg.learner or PAPER_LEARNER
    faults = soak_faults(cfg.flown_learner, faults)
    schedule = fault_schedule(cfg.seed, duration, fault_every, faults)
    options = {**cfg.options} if cfg.guard else {**cfg.options, "guard_rails": False}
    setup = FlightSetup("adaptive", schedule_scenario(schedule), reference, duration=duration, seed=cfg.seed,
                        model_path=cfg.model_path, options=options, guard_estimates=cfg.guard,
                        learner=learner)
    flight = build(setup)
    steps = int(round(duration / setup.control_dt))
    x_des, _ = FlatnessPlanner(flight.vehicle).plan(flight.reference, np.arange(steps) * setup.control_dt)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"soak_s{cfg.seed}.jsonl"
    log.write_text("")

    def keep(row):
        with log.open("a") as f:
            f.write(json.dumps(json_safe(row)) + "\n")

    meter = SoakMeter(x_des, flight.controller, setup.control_dt, schedule, sink=keep, minute_s=minute_s,
                      counters=lambda: flight_counters(flight.guard, flight.controller, flight.plant))
    record = fly(setup, flight=flight, on_step=meter, keep_steps=False)  # the meter keeps the minutes
    meter.close_minute(record.crash_reason)  # the crash's minute, or a last partial minute
    rows = meter.rows
    for m in range(len(rows), int(math.ceil(duration / minute_s - 1e-9))):  # not flown after the crash
        rows.append({**rows[-1], "variant": f"minute_{m + 1}", "minute": m + 1, "step_ms_median": math.nan,
                     "step_ms_p99": math.nan, "rss_mb": math.nan, "position_rmse_m": math.nan,
                     "crash_reason": "not flown (crashed before)", "faults": ""})
    for r in rows:
        r["schedule_faults"] = len(schedule)
    if plot:
        plot_soak(rows, out / f"soak_s{cfg.seed}.png", title=f"soak: {minutes:g} min, seed {cfg.seed}, "
                  f"{len(schedule)} faults, guard {'on' if cfg.guard else 'off'}")
    (out / f"soak_s{cfg.seed}_setup.json").write_text(json.dumps(json_safe(
        {"setup": setup.as_dict(), "schedule": schedule, "stop_reason": record.crash_reason,
         "config": dataclasses.asdict(cfg)}), indent=1))
    return rows


def soak_goals(rows: list[dict]) -> dict:
    """The soak's goals from its per-minute rows: crash, learner finite, step-time growth (median of
    the last flown minute vs the second, or the first if only one: of the CPU time per step where the
    rows have it, ``time_clock`` "cpu", else of the wall time, "wall"; both growths are returned;
    ``time_flat`` None, not judged, with fewer than :data:`FLAT_TIME_MIN_PERIODS` flown periods
    after the first), memory slope [MB/min] (least squares from the second minute on)."""
    flown = [r for r in rows if _finite(r.get("rss_mb"))]  # (JSON gives a minute not flown as null)
    if not flown:
        return {"crashed": True, "learner_finite": not any(_nonfinite(r) for r in rows),
                "step_time_growth": math.nan, "step_wall_time_growth": math.nan, "time_clock": "wall",
                "memory_mb_per_min": math.nan, "time_flat": False, "memory_flat": False}
    base = flown[1] if len(flown) > 2 else flown[0]
    tail = [r for r in flown if r["minute"] >= base["minute"]]

    def growth(key):
        return flown[-1][key] / base[key] - 1.0

    has_cpu = all(_finite(r.get("step_cpu_ms_median")) for r in (base, flown[-1]))
    judged = growth("step_cpu_ms_median") if has_cpu else growth("step_ms_median")
    slope = float(np.polyfit([r["minute"] for r in tail], [r["rss_mb"] for r in tail], 1)[0]) \
        if len(tail) > 1 else 0.0
    return {"crashed": any(bool(r["crashed"]) for r in rows),
            "learner_finite": not any(_nonfinite(r) for r in rows),
            "step_time_growth": float(judged), "step_wall_time_growth": float(growth("step_ms_median")),
            "time_clock": "cpu" if has_cpu else "wall", "memory_mb_per_min": slope,
            "time_flat": bool(judged < FLAT_TIME_GROWTH) if len(flown) > FLAT_TIME_MIN_PERIODS else None,
            "memory_flat": bool(slope < FLAT_MEMORY_MB_PER_MIN)}


def _finite(value) -> bool:
    return value is not None and math.isfinite(value)


def _nonfinite(row: dict) -> int:
    """Seeds whose learner was non-finite (a per-seed row's ``learner_finite`` or an aggregated row's
    ``learner_nonfinite``)."""
    return int(row["learner_nonfinite"]) if "learner_nonfinite" in row else int(not row["learner_finite"])


def soak_summary(rows: list[dict]) -> str:
    """Markdown: one line per minute (per-seed rows, or rows aggregated over seeds: then numbers are
    means over the seeds that flew the whole minute), then the goals stated as met or not."""
    from almpc.experiments.paper import _fmt

    lines = ["| minute | step median [ms] | step p99 [ms] | step CPU median / p99 [ms] | RSS [MB] "
             "| position RMSE [m] | learner nonfinite | crashed | faults | MPC failed (cum.) "
             "| fallbacks (cum.) | learner rolled back (cum.) |",
             "|" + "---|" * 12]
    for r in rows:
        minute = r["variant"].removeprefix("minute_")  # (an aggregated crash minute has no mean "minute")
        cpu = f"{_fmt(r.get('step_cpu_ms_median'))} / {_fmt(r.get('step_cpu_ms_p99'))}" \
            if r.get("step_cpu_ms_median") is not None else "-"
        lines.append(f"| {minute} | {_fmt(r['step_ms_median'])} | {_fmt(r['step_ms_p99'])} | {cpu} | "
                     f"{_fmt(r['rss_mb'])} | {_fmt(r['position_rmse_m'])} | "
                     f"{_nonfinite(r)} | {int(r['crashed'])} | {r.get('faults') or '-'} | "
                     f"{r.get('count_mpc_failed', '')} | {r.get('count_fallback_commands', '')} | "
                     f"{r.get('count_learner_rolled_back', '')} |")
    g = soak_goals(rows)
    yes = {True: "met", False: "**not met**",
           None: f"not judged (fewer than {FLAT_TIME_MIN_PERIODS} periods after the first)"}
    return ("\n".join(lines) + "\n\n**Goals.** No crash: " + yes[not g["crashed"]]
            + ". Learner finite throughout: " + yes[g["learner_finite"]]
            + f". Flat step time ({_clock_words(g)} median growth {100 * g['step_time_growth']:+.1f} %, "
            f"limit {100 * FLAT_TIME_GROWTH:.0f} %; wall time {100 * g['step_wall_time_growth']:+.1f} %): "
            + yes[g["time_flat"]]
            + f". Flat memory ({g['memory_mb_per_min']:+.2f} MB/min, limit {FLAT_MEMORY_MB_PER_MIN:g}): "
            + yes[g["memory_flat"]] + ".\n")


def _clock_words(goals: dict) -> str:
    return "CPU time per step" if goals["time_clock"] == "cpu" else "wall time per step"


def plot_soak(rows: list[dict], path: Path, title: str = "soak") -> Path:
    """Step time (median, p99), memory and position RMSE per minute, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = [r["minute"] for r in rows]
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax[0].plot(m, [r["step_ms_median"] for r in rows], "o-", label="median")
    ax[0].plot(m, [r["step_ms_p99"] for r in rows], "s--", label="p99")
    ax[0].plot(m, [r.get("step_cpu_ms_median", math.nan) for r in rows], "^-", label="CPU median")
    ax[0].set_ylabel("control step [ms]")
    ax[0].legend()
    ax[1].plot(m, [r["rss_mb"] for r in rows], "o-")
    ax[1].set_ylabel("process RSS [MB]")
    ax[2].plot(m, [r["position_rmse_m"] for r in rows], "o-")
    ax[2].set_ylabel("position RMSE [m]")
    ax[2].set_xlabel("simulated minute")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
