"""The loop threads' CPU per step (benchmarks), and the lockstep breakdown that prints it."""

import time

import pytest

from gcs_tools.bench.autopilot import markdown
from morph_core.stepcpu import StepCpu


def _spin(seconds: float) -> None:
    t0 = time.thread_time()
    while time.thread_time() - t0 < seconds:
        pass


def test_cpu_per_step_counts_between_the_first_and_the_last_sample_only():
    cpu = StepCpu(every=10)
    assert cpu.as_dict() == {"steps": 0, "us_per_step": None, "wall_us_per_step": None}
    _spin(0.05)  # before the first step: not counted
    for steps in range(1, 22):
        cpu.tick(steps)
        _spin(0.001)
    _spin(0.05)  # after the last sample (step 21): not counted
    d = cpu.as_dict()
    assert d["steps"] == 20  # samples at steps 1, 11 and 21
    assert 900 <= d["us_per_step"] < 5000  # 1 ms of this thread's CPU per step, never the 100 ms outside


def test_wall_per_step_is_the_pace_between_the_first_and_the_last_sample(monkeypatch):
    """A flight's start-up before its first step and the process's exit after its last are not its pace."""
    from morph_core import stepcpu

    wall, cpu_s = [100.0], [5.0]
    monkeypatch.setattr(stepcpu.time, "perf_counter", lambda: wall[0])
    monkeypatch.setattr(stepcpu.time, "thread_time", lambda: cpu_s[0])
    cpu = StepCpu(every=10)
    wall[0] += 0.4  # arming, the first step's trims
    for steps in range(1, 22):
        cpu.tick(steps)
        wall[0] += 150e-6  # 150 us a step, of which 100 us on this thread
        cpu_s[0] += 100e-6
    wall[0] += 0.35  # after the last sample: the plant's exit
    d = cpu.as_dict()
    assert d["steps"] == 20
    assert d["wall_us_per_step"] == pytest.approx(150.0) and d["us_per_step"] == pytest.approx(100.0)


def test_one_sample_is_no_measurement():
    cpu = StepCpu(every=1000)
    for steps in range(1, 500):
        cpu.tick(steps)
    assert cpu.as_dict()["us_per_step"] is None


def test_the_breakdown_prints_cpu_and_log_columns_and_a_dash_where_a_tree_has_none():
    plant_step = {
        "path": "numpy",
        "realtime_factor": 1.0,
        "realtime_factor_cpu": 1.0,
        "us_per_step": 1.0,
        "goal_realtime_factor": 5000.0,
    }
    row = {
        "path": "compiled",
        "row": "lqr_fixed_span",
        "noise": "none",
        "realtime_factor": 50.0,
        "goal_realtime_factor": 80.0,
        "round_trip_us": 200.0,
        "plant_us": {"parse": 5.0, "physics": 3.0, "encode": 10.0, "send": 20.0, "log": 4.0},
        "autopilot_state_to_command_us": {"median": 60.0, "p99": 90.0},
        "cpu_us_per_step": {"plant": 45.5, "autopilot": None},
        "identity_states": 61,
        "steps": 6001,
        "realtime_factor_end_to_end": 41.25,
    }
    r = {
        "date": "2026-12-21 01:00:00",
        "machine": {"cpus": 2, "python": "3.11", "load_average": [1.0, 1.0, 1.0]},
        "plant_step": [plant_step, {**plant_step, "path": "compiled"}],
        "in_process": [],
        "lockstep": [row],
    }
    line = next(l for l in markdown(r).splitlines() if l.startswith("| lqr_fixed_span, noise none"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    # round trip, the plant's five parts, the autopilot's latency, the rest (the log is off the round trip)
    assert cells[2:10] == ["200", "5.0", "3.0", "10.0", "20.0", "4.0", "60.0", "102"]
    assert cells[10:12] == ["45.5", "-"]
    assert cells[13] == "41.2"  # end to end, beside the loop's pace


def test_the_breakdown_says_what_polling_gains_over_sleeping_per_row():
    base = {
        "row": "lqr_fixed_span",
        "noise": "none",
        "goal_realtime_factor": 80.0,
        "round_trip_us": 200.0,
        "plant_us": {},
        "autopilot_state_to_command_us": {"median": 60.0},
        "identity_states": 61,
        "steps": 6001,
    }
    rows = [
        {**base, "path": "numpy", "realtime_factor": 10.0},
        {**base, "path": "compiled, sleeping", "realtime_factor": 20.0},
        {**base, "path": "compiled", "realtime_factor": 30.0},
        {**base, "row": "csdre_manifold", "noise": "paper", "path": "compiled", "realtime_factor": 30.0},
    ]
    r = {
        "date": "2026-12-21 01:00:00",
        "machine": {"cpus": 2, "python": "3.11", "load_average": [1.0, 1.0, 1.0]},
        "plant_step": [
            {
                "path": p,
                "realtime_factor": 1.0,
                "realtime_factor_cpu": 1.0,
                "us_per_step": 1.0,
                "goal_realtime_factor": 5000.0,
            }
            for p in ("numpy", "compiled")
        ],
        "in_process": [],
        "lockstep": rows,
    }
    text = markdown(r)
    # the row without a sleeping run says nothing; compiled / numpy stays the two paths' ratio
    assert "Polling before sleeping (the default) against sleeping at once, compiled: lqr_fixed_span 1.50x." in text
    line = next(
        l for l in text.splitlines() if l.startswith("| lqr_fixed_span, lockstep MAVLink") and "| compiled |" in l
    )
    assert line.rstrip().endswith("| 3.0 |")
