"""MAVLink's integer wire units, converted in one module: round trips, clamping, non-finite values."""

import math

import pytest

from morph_core import wire_units as w


@pytest.mark.parametrize("deg", [47.397742, -122.0840575, 0.0, 8.5456074])
def test_degE7_round_trips_to_the_field_resolution(deg):
    assert w.e7_to_deg(w.deg_to_e7(deg)) == pytest.approx(deg, abs=0.5e-7)
    assert w.lon_e7(deg) == w.deg_to_e7(deg)  # inside the field's range: no clamping


def test_positions_are_clamped_to_the_earth_and_nan_is_zero():
    assert w.lat_e7(95.0) == 900_000_000 and w.lat_e7(-95.0) == -900_000_000
    assert w.lon_e7(200.0) == 1_800_000_000 and w.lon_e7(-200.0) == -1_800_000_000
    assert w.lat_e7(math.nan) == 0 and w.lon_e7(math.inf) == 0
    assert w.m_to_mm(math.nan) == 0


def test_altitude_speed_and_heading_fields():
    assert w.m_to_mm(5000.0) == 5_000_000 and w.mm_to_m(5_000_000) == 5000.0
    assert w.m_to_mm(1e12) == 2**31 - 1 and w.m_to_mm(-1e12) == -(2**31)
    assert w.m_s_to_cm_s(40.004) == 4000 and w.cm_s_to_m_s(4000) == 40.0
    assert w.m_s_to_cm_s(-400.0) == -32768 and w.m_s_to_cm_s(-1.0, 0, w.UINT16_MAX) == 0
    assert w.m_s_to_cm_s(1000.0, 0, w.UINT16_MAX) == 65535
    assert w.heading_cdeg(math.radians(-90.0)) == 27000
    assert w.heading_deg(math.radians(359.9)) == 359  # clamped, not wrapped
    assert w.heading_cdeg(math.radians(359.999)) == 35999


def test_clamp_ints_is_clamp_int_of_each_value():
    import random

    rng = random.Random(3)
    special = [math.nan, math.inf, -math.inf, 0.5, 1.5, -0.5, -2.5, 2**31 + 0.4, -(2**31) - 7.0, 1e300, -0.0]
    for _ in range(300):
        n = rng.randrange(1, 12)
        values = tuple(rng.choice(special) if rng.random() < 0.3 else rng.uniform(-1e10, 1e10) for _ in range(n))
        lows = tuple(rng.choice([-32768, 0, -(2**31), -900_000_000]) for _ in range(n))
        highs = tuple(rng.choice([32767, 65535, 2**31 - 1, 900_000_000]) for _ in range(n))
        got = w.clamp_ints(values, lows, highs)
        want = tuple(w.clamp_int(v, lo, hi) for v, lo, hi in zip(values, lows, highs))
        assert got == want and all(type(g) is int for g in got), values


def test_the_state_message_integers_are_the_wire_units_of_each_field():
    from morph_core.simlink import MILLI_G_PER_M_S2, ActuatorCommand, SimState, _state_ints

    for v in (40.0, math.nan, 1e9, -1e9, math.inf, 12.345):
        s = SimState(
            1000, v, 0.1, 0.1, 0.0, v * 100.0, 0.0, v, -v, (v, -v, 0.25), (v, 0.0, -9.8), v / 2,
            ActuatorCommand(0.0, 50.0, 0.2),
        )  # fmt: skip
        want = (
            w.lat_e7(s.lat_deg),
            w.lon_e7(s.lon_deg),
            w.m_to_mm(s.alt_m),
            w.m_s_to_cm_s(v),
            w.m_s_to_cm_s(-v),
            w.m_s_to_cm_s(0.25),
            w.m_s_to_cm_s(s.ind_airspeed_m_s, 0, w.UINT16_MAX),
            w.m_s_to_cm_s(s.airspeed_m_s, 0, w.UINT16_MAX),
            w.clamp_int(v * MILLI_G_PER_M_S2, -32768, 32767),
            w.clamp_int(0.0, -32768, 32767),
            w.clamp_int(-9.8 * MILLI_G_PER_M_S2, -32768, 32767),
        )
        assert _state_ints(s) == want, v
