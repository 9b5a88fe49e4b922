"""A scenario flown through the full MAVLink SITL gives the J it gives in process (within 0.5 %): the
vehicle, the mission timing and the plant are the same; only the sim link's quantized sensors differ."""

from dataclasses import replace
from pathlib import Path

import pytest

from gcs_tools.scenarios import fly, load_scenario
from gcs_tools.scenarios.parity import GOAL_PCT


@pytest.mark.slow
@pytest.mark.process
@pytest.mark.parametrize(
    "name, controller, seconds",
    [
        ("speed-step-30-50", "lqr_span_input", 30.0),  # three targets: the mission's timing on the vehicle's clock
        ("turbulence-moderate", "lqr_fixed_span_jw", 20.0),  # a row with parameters, and the turbulence's stream
        ("paper", f"{Path(__file__).resolve().parents[1] / 'examples' / 'pid_controller.py'}:CascadedPd", 10.0),
    ],
)
def test_J_through_mavlink_is_within_half_a_percent_of_J_in_process(name, controller, seconds):
    s = load_scenario(name)
    if len(s.targets) > 1:  # the same steps, sooner: the third target at 15 s
        s = replace(s, targets=(*s.targets[:2], replace(s.targets[2], time_s=15.0)))
    s = replace(s, duration_s=seconds)
    a = fly(s, controller, 7)
    b = fly(s, controller, 7, through="mavlink")
    print(f"\n{name} {controller}: J {a.metrics['J']:.2f} in process, {b.metrics['J']:.2f} through MAVLink")
    assert abs(b.metrics["J"] / a.metrics["J"] - 1.0) * 100.0 < GOAL_PCT
    assert a.metrics["failed"] == b.metrics["failed"]
    assert b.metrics["flown_s"] == pytest.approx(seconds)
