"""The metric extractor against hand computations, and its span position against the plant's own."""

import math
from dataclasses import replace

import numpy as np
import pytest

from gcs_tools.scenarios import METRIC_KEYS, extract, fly, load_scenario
from gcs_tools.scenarios.metrics import (
    ALPHA_STALL_RAD,
    SPAN_DEV_WEIGHT,
    SPAN_RATE_WEIGHT,
    FlightEvents,
    empty_metrics,
    span_position,
)
from morph_core.trim import TrimPoint

TRIM = TrimPoint(40.0, 5000.0, 0.2, 0.1, 0.1, -0.3, 40.0, 0.0)


def _cols(seconds=60.0, dt=0.01, **over):
    t = np.arange(0, round(seconds / dt) + 1) * dt
    c = {
        "time_s": t,
        "V_m_s": np.full_like(t, 40.0),
        "alpha_rad": np.full_like(t, 0.1),
        "theta_rad": np.full_like(t, 0.1),
        "q_rad_s": np.zeros_like(t),
        "alt_m": np.full_like(t, 5000.0),
        "track_m": 40.0 * t,
        "elevator_rad": np.full_like(t, -0.3),
        "throttle_pct": np.full_like(t, 40.0),
        "span": np.full_like(t, 0.2),
        "cmd_elevator_rad": np.full_like(t, -0.3),
        "cmd_throttle_pct": np.full_like(t, 40.0),
        "cmd_span": np.full_like(t, 0.2),
    }
    for k in ("elevator_rad", "throttle_pct", "span", "cmd_elevator_rad", "cmd_throttle_pct", "cmd_span"):
        c[k][0] = np.nan  # row 0: before the first command
    c.update(over)
    return c


def _scenario(seconds=60.0):
    return replace(load_scenario("paper"), duration_s=seconds)


def test_J_is_the_papers_integral_over_a_hand_computed_flight():
    c = _cols(V_m_s=np.full(6001, 41.0), alt_m=np.full(6001, 5002.0))
    c["throttle_pct"][1:] = 42.0
    m = extract(c, _scenario(), [TRIM])
    # 1/2 (20 * 1^2 + 2 * 2^2 + 0.25 * 2^2) per second, for 60 s
    assert m["J"] == pytest.approx(0.5 * (20 + 8 + 1) * 60, rel=1e-9)
    assert m["J_total"] == m["J"] and m["J_span_dev"] == 0.0
    assert m["rms_airspeed_error_m_s"] == pytest.approx(1.0) and m["max_alt_error_m"] == pytest.approx(2.0)
    assert math.isnan(m["settle_time_s"]) and m["failed"] and m["failure_reason"].startswith("not settled")
    assert set(m) == set(METRIC_KEYS) == set(empty_metrics("x"))


def test_settle_time_and_its_band():
    v = np.full(6001, 40.2)
    v[:1000] = 42.0  # 2 m/s off until t = 9.99 s
    m = extract(_cols(V_m_s=v, alt_m=np.full(6001, 5000.5)), _scenario(), [TRIM])
    assert m["settle_time_s"] == pytest.approx(10.0) and not m["failed"]


def test_settle_time_counts_from_the_last_target_and_each_segment():
    s = load_scenario("speed-step-30-50")
    trims = [replace(TRIM, airspeed_m_s=t.airspeed_m_s) for t in s.targets]
    n = s.steps + 1
    t = np.arange(n) * s.step_s
    v = np.where(t < 5.0, 30.0, np.where(t < 65.0, 50.0, 30.0))
    v[(t >= 65.0) & (t < 75.0)] = 35.0  # 10 s to settle after the last switch
    v[(t >= 5.0) & (t < 25.0)] = 45.0  # 20 s in the middle segment
    m = extract(_cols(s.duration_s, V_m_s=v), s, trims)
    assert m["settle_time_s"] == pytest.approx(10.0) and m["settle_time_max_s"] == pytest.approx(20.0)


def test_time_on_each_limit():
    c = _cols()
    c["cmd_elevator_rad"][1:101] = 0.7  # 1 s on the elevator limit
    c["cmd_throttle_pct"][101:301] = 100.0  # 2 s full throttle
    c["cmd_throttle_pct"][301:351] = 0.0  # 0.5 s idle
    m = extract(c, _scenario(), [TRIM])
    assert m["time_elevator_limit_s"] == pytest.approx(1.0)
    assert m["time_throttle_high_s"] == pytest.approx(2.0) and m["time_throttle_low_s"] == pytest.approx(0.5)
    assert m["tv_throttle_pct"] == pytest.approx(60 + 100 + 40)


def test_span_effort_and_time_on_the_span_limits():
    """A span demand of 1.0 for 10 s from 0.2: the rate limit (0.25 /s) takes 3.2 s to travel, then it sits at 1."""
    s = _scenario()
    c = _cols()
    c["cmd_span"][1:1001] = 1.0
    xi = span_position(c["cmd_span"], s)
    assert xi[320] == pytest.approx(1.0) and xi[319] < 1.0 and xi[-1] == pytest.approx(0.2)
    m = extract(c, s, [TRIM])
    assert m["time_span_rate_limit_s"] == pytest.approx(6.4, abs=0.02)  # up and back down
    assert m["time_span_at_1_s"] == pytest.approx(10.0 - 3.2 + 0.01, abs=0.02)
    rate_int = 2 * 3.2 * 0.25**2  # (0.25 /s)^2 for 6.4 s
    assert m["span_rate_int_1_s"] == pytest.approx(rate_int, rel=1e-3)
    assert m["J_span_rate"] == pytest.approx(0.5 * SPAN_RATE_WEIGHT * rate_int, rel=1e-3)
    assert m["J_span_dev"] == pytest.approx(0.5 * SPAN_DEV_WEIGHT * m["span_dev_int_s"])
    assert m["J_total"] == pytest.approx(m["J"] + m["J_span_dev"] + m["J_span_rate"])


def test_the_span_position_is_the_plants_own_with_lags_and_a_slow_rate():
    s = replace(load_scenario("slow-span-lag"), duration_s=20.0)
    r = fly(s, "lqr_span_input", 0, trajectory=True)
    xi = span_position(r.trajectory["cmd_span"], s)
    assert np.ptp(xi) > 0.2  # it moved
    assert np.array_equal(xi[1:], r.trajectory["span"][1:])  # and exactly as the plant did
    jam = replace(s, plant=s.plant.with_changes(xi_fixed=0.3))
    assert (span_position(r.trajectory["cmd_span"], jam) == 0.3).all()


@pytest.mark.parametrize(
    "what, change, reason",
    [
        ("stall", {"alpha_rad": 0.36}, "stall"),
        ("airspeed floor", {"V_m_s": 28.5}, "limits: airspeed fell"),
        ("altitude", {"alt_m": 9100.0}, "limits: altitude"),
    ],
)
def test_failure_reasons(what, change, reason):
    ((key, value),) = change.items()
    c = _cols()
    c[key] = c[key].copy()
    c[key][3000] = value
    m = extract(c, _scenario(), [TRIM])
    assert m["failed"] and m["failure_reason"].startswith(reason), m["failure_reason"]
    if what == "stall":
        assert m["stall_margin_rad"] == pytest.approx(ALPHA_STALL_RAD - 0.36)


def test_an_event_of_the_flight_comes_first_and_a_short_flight_fails():
    c = _cols()
    assert (
        extract(c, _scenario(), [TRIM], FlightEvents("diverged: hit the ground", 60.0))["failure_reason"]
        == "diverged: hit the ground"
    )
    short = {k: v[:501] for k, v in c.items()}
    m = extract(short, _scenario(), [TRIM], FlightEvents("", 5.0))
    assert m["failure_reason"].startswith("stopped at 5.00 s") and m["flown_s"] == pytest.approx(5.0)
    assert not extract(c, _scenario(), [TRIM])["failed"]


def test_with_actuator_noise_the_equilibrium_is_judged_by_its_mean():
    s = load_scenario("noise-10pct")
    rng = np.random.default_rng(0)
    jitter = _cols(V_m_s=40.0 + 0.6 * rng.standard_normal(6001))  # never in the band, centred on it
    m = extract(jitter, s, [TRIM])
    assert math.isnan(m["settle_time_s"]) and not m["failed"] and abs(m["final_mean_airspeed_error_m_s"]) < 0.1
    off = _cols(V_m_s=40.8 + 0.6 * rng.standard_normal(6001))  # centred 0.8 m/s away
    assert extract(off, s, [TRIM])["failure_reason"].startswith("not settled: the last 10 s average +0.8")
    assert extract(jitter, _scenario(), [TRIM])["failure_reason"].startswith("not settled: ends")  # no noise
