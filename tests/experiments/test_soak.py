"""The soak's per-minute statistics (injected clock and memory), its fault schedule, a tiny real run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from almpc.experiments import paper, soak
from almpc.flight.loop import Step


class _Clock:
    def __init__(self, durations):
        self._t, self._d = 0.0, iter(durations)

    def __call__(self):
        t = self._t
        self._t += next(self._d, 0.0)
        return t


def test_meter_gives_each_minutes_step_time_memory_and_rmse():
    per_minute, minutes = 100, 2
    x_des = np.zeros((per_minute * minutes, 13))
    # step k lasts 1 ms, every 10th 11 ms (the time from step k's sink call to step k+1's)
    durations = [0.011 if k % 10 == 9 else 0.001 for k in range(per_minute * minutes)]
    memory = iter([100.0, 103.0])
    rows = []
    cpu = [d / 2 for d in durations]  # the process ran for half of each step's wall time
    meter = soak.SoakMeter(x_des, controller=None, control_dt=0.01, schedule=[(0.5, "nan_burst"), (1.2, "x")],
                           minute_s=1.0, sink=rows.append, clock=_Clock(durations), cpu_clock=_Clock(cpu),
                           memory=lambda: next(memory))
    for k in range(per_minute * minutes):
        x = np.zeros(13)
        x[0] = 0.1 if k < per_minute else (0.3 if k % 2 else 0.4)  # minute 2: RMSE sqrt((0.09+0.16)/2)
        meter(Step(k, k * 0.01, x, x, None, None, {}))
    assert [r["minute"] for r in rows] == [1, 2] and rows == meter.rows
    first, second = rows
    # minute 1 holds the intervals between its 100 sink calls: 99 of them (90 of 1 ms, 9 of 11 ms)
    expected = np.array([11.0 if k % 10 == 9 else 1.0 for k in range(99)])
    assert first["step_ms_median"] == pytest.approx(1.0, abs=1e-9)
    assert first["step_ms_p99"] == pytest.approx(np.percentile(expected, 99), abs=1e-9)
    assert first["step_cpu_ms_median"] == pytest.approx(0.5, abs=1e-9)
    assert first["step_cpu_ms_p99"] == pytest.approx(np.percentile(expected / 2, 99), abs=1e-9)
    assert first["position_rmse_m"] == pytest.approx(0.1, abs=1e-12)
    assert second["position_rmse_m"] == pytest.approx(np.sqrt(0.125), abs=1e-12)
    assert (first["rss_mb"], second["rss_mb"]) == (100.0, 103.0)
    assert first["faults"] == "nan_burst@0.5" and second["faults"] == "x@1.2"
    assert first["learner_finite"] and not first["crashed"]


def test_goals_flat_and_growing():
    def rows(rss, ms):
        return [{"minute": i + 1, "variant": f"minute_{i + 1}", "rss_mb": r, "step_ms_median": m,
                 "crashed": False, "learner_finite": True}
                for i, (r, m) in enumerate(zip(rss, ms, strict=True))]

    flat = soak.soak_goals(rows([300, 200, 200.5, 200, 200.5, 200], [9, 5, 5.2, 5.1, 5.0, 5.1]))  # 1: warm-up
    assert flat["time_flat"] and flat["memory_flat"]
    assert flat["memory_mb_per_min"] == pytest.approx(0.0, abs=0.1)
    grow = soak.soak_goals(rows([200, 200, 210, 220, 230, 240], [5, 5, 6, 7, 7, 7]))
    assert grow["memory_mb_per_min"] == pytest.approx(10.0) and not grow["memory_flat"]
    assert grow["step_time_growth"] == pytest.approx(0.4) and not grow["time_flat"]
    assert grow["time_clock"] == "wall"  # rows without CPU times (older caches): the wall time judged
    short = soak.soak_goals(rows([200, 200, 200, 200], [5, 5, 6, 7]))  # 3 periods after the warm-up
    assert short["time_flat"] is None and short["step_time_growth"] == pytest.approx(0.4)
    text = soak.soak_summary([{**r, "step_ms_p99": 9.0, "position_rmse_m": 0.05, "crash_reason": ""}
                              for r in rows([200, 200, 200, 200], [5, 5, 6, 7])])
    assert "not judged (fewer than 5 periods after the first)" in text


def test_the_flat_time_goal_judges_the_cpu_time_per_step_and_reports_the_wall_time():
    """A loaded machine: the wall time per step doubles while the process's CPU time per step stays
    flat -> flat (a leak would grow the CPU time: not flat)."""
    def rows(wall, cpu):
        return [{"minute": i + 1, "variant": f"minute_{i + 1}", "rss_mb": 200.0, "step_ms_median": w,
                 "step_cpu_ms_median": c, "step_cpu_ms_p99": 2 * c, "step_ms_p99": 2 * w, "crashed": False,
                 "learner_finite": True, "position_rmse_m": 0.05}
                for i, (w, c) in enumerate(zip(wall, cpu, strict=True))]

    loaded = soak.soak_goals(rows([2.0, 1.0, 1.5, 2.0, 2.0, 2.0], [1.2, 0.8, 0.82, 0.84, 0.83, 0.84]))
    assert loaded["time_clock"] == "cpu" and loaded["time_flat"]
    assert loaded["step_time_growth"] == pytest.approx(0.05)
    assert loaded["step_wall_time_growth"] == pytest.approx(1.0)
    leak = soak.soak_goals(rows([1.0] * 6, [0.8, 0.8, 1.0, 1.2, 1.2, 1.2]))
    assert not leak["time_flat"] and leak["step_time_growth"] == pytest.approx(0.5)
    text = soak.soak_summary(rows([2.0, 1.0, 1.5, 2.0, 2.0, 2.0], [1.2, 0.8, 0.82, 0.84, 0.83, 0.84]))
    assert "CPU time per step median growth +5.0 %" in text and "wall time +100.0 %" in text
    assert "| 2 | 1 | 2 | 0.8 / 1.6 |" in text


def test_a_crashed_soak_read_back_from_json_aggregates_and_renders():
    """A soak that crashed in minute 2 of 3, its rows through strict JSON (NaN -> null) as the report's
    cache gives them, aggregated over seeds: every number keeps its column (NaN where no seed flew the
    minute), and the table and goals render, crash stated."""
    from almpc.io import dumps_strict

    flown = {"step_ms_median": 1.0, "step_ms_p99": 2.0, "rss_mb": 300.0, "position_rmse_m": 0.05}
    rows = [{"variant": "minute_1", "controller": "adaptive", "minute": 1, **flown, "crashed": False,
             "crash_reason": "", "status": "completed", "learner_finite": True, "faults": "nan_burst@20"}]
    rows += [{"variant": f"minute_{m}", "controller": "adaptive", "minute": m,
              **dict.fromkeys(flown, float("nan")), "crashed": True, "crash_reason": "ground contact",
              "status": "crashed", "learner_finite": True, "faults": ""} for m in (2, 3)]
    back = json.loads(dumps_strict(rows))
    assert back[2]["step_ms_median"] is None
    goals = soak.soak_goals(back)  # the per-seed rows as the report's claims read them
    assert goals["crashed"] and goals["learner_finite"] and goals["step_time_growth"] == 0.0
    agg = paper.aggregate_seeds([back])
    assert [r["step_ms_median"] for r in agg][0] == 1.0 and np.isnan(agg[2]["step_ms_median"])
    assert agg[0]["faults"] == "nan_burst@20"  # the minute's faults survive the aggregation
    other = [{**r, "faults": "lr_shock@21" if r["minute"] == 1 else ""} for r in back]
    two = paper.aggregate_seeds([back, other])
    assert two[0]["faults"] == "seed 1: nan_burst@20; seed 2: lr_shock@21" and two[1]["faults"] == ""
    assert np.isnan(agg[2]["rss_mb_std"]) and agg[2]["crashed"] == 1
    text = soak.soak_summary(agg)
    assert "| 3 |" in text and "No crash: **not met**" in text and "| nan_burst@20 |" in text


def test_schedule_is_seeded_and_spaced():
    a = soak.fault_schedule(3, 600.0)
    assert a == soak.fault_schedule(3, 600.0) and a != soak.fault_schedule(4, 600.0)
    times = np.array([t for t, _ in a])
    assert len(a) == 29 and np.all(np.abs(times - 20.0 * np.arange(1, 30)) <= 5.0)
    assert {name for _, name in a} <= set(soak.SOAK_FAULTS) and "rotor_loss" not in soak.SOAK_FAULTS
    assert soak.schedule_scenario([(20.5, "nan_burst")]) == "default+nan_burst:t=20.5"
    with pytest.raises(ValueError, match="fault_every"):
        soak.fault_schedule(0, 60.0, every=0.0)


def test_tiny_soak_run(tmp_path):
    cfg = paper.ExperimentConfig(out=str(tmp_path), seeds=1)
    rows = soak.run_soak(cfg, minutes=0.15, fault_every=1.5, faults=("nan_burst",), minute_s=4.0)
    assert [r["minute"] for r in rows] == [1, 2, 3]  # 9 s: two 4 s periods and a partial one
    assert all(not r["crashed"] and r["learner_finite"] for r in rows)
    assert all(r["rss_mb"] > 0 and r["step_ms_median"] > 0 for r in rows)
    schedule = soak.fault_schedule(0, 9.0, 1.5, ("nan_burst",))
    assert len(schedule) == 2 and rows[0]["faults"] == " ".join(f"nan_burst@{t:g}" for t, _ in schedule)
    assert rows[-1]["count_estimates_rejected"] == 20  # two nan_bursts of 10 steps (cumulative)
    logged = [json.loads(line) for line in (tmp_path / "soak_s0.jsonl").read_text().splitlines()]
    assert [r["minute"] for r in logged] == [1, 2, 3] and (tmp_path / "soak_s0.png").is_file()
    assert "No crash: met" in soak.soak_summary(rows)
    aggregated = paper.aggregate_seeds([rows])  # as `almpc experiment soak` tables them
    assert aggregated[-1]["count_estimates_rejected"] == 20 and aggregated[0]["learner_nonfinite"] == 0
    assert "Learner finite throughout: met" in soak.soak_summary(aggregated)
