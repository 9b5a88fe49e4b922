"""The actuators' mean offset from their commands (:mod:`autopilot.actuator_bias`): clipped noise is measured
and taken out of the command, an actuator that follows exactly leaves the command untouched, a channel with a
finding is left alone, hostile readings are skipped, and the paper's literal noise ends on its target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.actuator_bias import ActuatorBias
from autopilot.params import ParamStore
from morph_core.simlink import ActuatorCommand

DT = 0.01


def _bias(tau: float = 5.0) -> ActuatorBias:
    p = ParamStore(None)
    p.set("ACT_BIAS_TAU", tau)
    return ActuatorBias(p.get)


def _fly_clipped_noise(tau: float, seconds: float = 60.0) -> np.ndarray:
    """A throttle of 0..100 % with noise of standard deviation 54.8 % clipped at its ends, commanded 42 %
    through the estimate: the throttle applied over the last 20 s."""
    est, rng = _bias(tau), np.random.default_rng(3)
    applied = []
    for k in range(int(seconds / DT)):
        sent = est.remove(ActuatorCommand(0.0, 42.0, 0.5))
        thr = min(100.0, max(0.0, sent.throttle_pct))  # the saturation
        y = min(100.0, max(0.0, thr + 54.77 * rng.standard_normal()))
        est.observe(k * DT, (0.0, thr, 0.5), ActuatorCommand(0.0, y, 0.5))
        applied.append(y)
    return np.array(applied[-int(20.0 / DT) :])


def test_clipped_noise_is_measured_and_taken_out_of_the_command():
    off, on = _fly_clipped_noise(0.0), _fly_clipped_noise(5.0)
    # clipped more at 0 than at 100: without the estimate the throttle applied averages ~45 %, not 42 %
    assert off.mean() - 42.0 > 2.0
    assert abs(on.mean() - 42.0) < 1.0


def test_an_actuator_that_follows_exactly_leaves_the_command_as_it_is():
    est = _bias()
    cmd = ActuatorCommand(-0.1, 40.0, 0.3)
    for k in range(500):
        est.observe(k * DT, (-0.1, 40.0, 0.3), cmd)
    assert est.bias == {"elevator": 0.0, "throttle": 0.0, "span": 0.0}
    assert est.remove(cmd) is cmd


def test_a_channel_with_a_finding_is_a_fault_not_an_offset():
    est = _bias()
    for k in range(500):  # a span 0.2 away from its model: an offset while nothing is found...
        est.observe(k * DT, (0.0, 40.0, 0.3), ActuatorCommand(0.0, 40.0, 0.5))
    assert est.bias["span"] == pytest.approx(0.2 * (1 - math.exp(-499 * DT / 5.0)), rel=0.01)
    est.observe(5.0, (0.0, 40.0, 0.3), ActuatorCommand(0.0, 40.0, 0.5), ("span",))  # ... cleared once it is found
    assert est.bias["span"] == 0.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_hostile_readings_are_skipped_and_a_gap_starts_afresh(bad):
    est = _bias()
    est.observe(0.0, (None, 40.0, None), ActuatorCommand(0.0, 50.0, 0.5))
    est.observe(0.01, (0.0, 40.0, 0.5), ActuatorCommand(bad, 50.0, bad))
    est.observe(0.02, (bad, bad, None), ActuatorCommand(0.0, bad, 0.5))
    assert all(math.isfinite(v) for v in est.bias.values()) and est.bias["throttle"] > 0.0
    est.observe(float("nan"), (0.0, 40.0, 0.5), ActuatorCommand(0.0, 40.0, 0.5))
    assert est.bias["throttle"] == 0.0
    est.observe(1.0, (None, 40.0, None), ActuatorCommand(0.0, 50.0, 0.5))
    est.observe(1.01, (None, 40.0, None), ActuatorCommand(0.0, 50.0, 0.5))
    assert est.bias["throttle"] > 0.0
    est.observe(5.0, (None, 40.0, None), ActuatorCommand(0.0, 50.0, 0.5))  # a 4 s gap: afresh
    assert est.bias["throttle"] == 0.0


@pytest.mark.slow
def test_the_papers_literal_noise_ends_on_its_target_and_did_not_without_the_estimate():
    """noise-30pct-variance (standard deviation 54.8 % of travel, REF_MODE 0 as the paper flies): the clipped
    noise's mean left the fixed-span LQR 1.75 m/s fast; with the estimate it ends inside the settle band."""
    from dataclasses import replace

    from gcs_tools.scenarios import fly, load_scenario

    s = load_scenario("noise-30pct-variance")
    on = fly(s, "lqr_fixed_span_jw", 0).metrics
    off = fly(replace(s, vehicle_params=(("ACT_BIAS_TAU", 0.0),)), "lqr_fixed_span_jw", 0).metrics
    assert not on["failed"], on["failure_reason"]
    assert abs(on["final_mean_airspeed_error_m_s"]) < 0.5 and abs(on["final_mean_alt_error_m"]) < 1.0
    assert off["failed"] and off["final_mean_airspeed_error_m_s"] > 1.0
