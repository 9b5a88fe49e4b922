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
