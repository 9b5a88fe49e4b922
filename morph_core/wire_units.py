"""MAVLink's integer wire units: the one place they are converted to and from SI units and degrees.

MAVLink carries positions as degE7 (degrees x 1e7, int32), altitudes in mm (int32), speeds in cm/s
(int16 or uint16) and headings in centidegrees (0..35999). Every encoder and decoder of the project
calls these functions, so a unit is converted in one way everywhere; a value outside the field's range
is clamped to it, and a non-finite one is sent as 0 (a wire integer has no NaN).
"""

from __future__ import annotations

import math

INT16_MIN, INT16_MAX = -32768, 32767
UINT16_MAX = 65535
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
LAT_E7_LIMIT, LON_E7_LIMIT = 900_000_000, 1_800_000_000
DEG_E7 = 1e7  # degE7 per degree


def clamp_int(value: float, lo: int, hi: int) -> int:
    """``value`` rounded to the nearest integer within [lo, hi]; 0 if it is not finite."""
    if not math.isfinite(value):
        return 0
    return int(max(lo, min(hi, round(value))))


def clamp_ints(values: tuple[float, ...], lows: tuple[int, ...], highs: tuple[int, ...]) -> tuple[int, ...]:
    """:func:`clamp_int` of each value with its bounds: the same integers, without a call per value (a
    sim-link state carries eleven, every step)."""
    try:
        rounded = [round(v) for v in values]
    except (ValueError, OverflowError):  # a NaN or an infinity among them: each on its own
        return tuple(clamp_int(v, lo, hi) for v, lo, hi in zip(values, lows, highs))
    return tuple(lo if r < lo else hi if r > hi else r for r, lo, hi in zip(rounded, lows, highs))


def deg_to_e7(deg: float) -> int:
    """Degrees to degE7, rounded, unclamped (a mission item's x/y in a global frame)."""
    return round(deg * DEG_E7)


def e7_to_deg(e7: float) -> float:
    """degE7 (a wire integer, or COMMAND_INT's float param5/param6) to degrees."""
    return e7 / DEG_E7


def lat_e7(lat_deg: float) -> int:
    """A latitude for an int32 degE7 field, clamped to +-90 deg."""
    return clamp_int(lat_deg * DEG_E7, -LAT_E7_LIMIT, LAT_E7_LIMIT)


def lon_e7(lon_deg: float) -> int:
    """A longitude for an int32 degE7 field, clamped to +-180 deg."""
    return clamp_int(lon_deg * DEG_E7, -LON_E7_LIMIT, LON_E7_LIMIT)


def m_to_mm(m: float) -> int:
    """Metres for an int32 millimetre field (altitudes)."""
    return clamp_int(m * 1000.0, INT32_MIN, INT32_MAX)


def mm_to_m(mm: float) -> float:
    return mm / 1000.0


def m_s_to_cm_s(v_m_s: float, lo: int = INT16_MIN, hi: int = INT16_MAX) -> int:
    """m/s for a cm/s field: int16 by default (velocities), ``lo=0, hi=UINT16_MAX`` for speeds."""
    return clamp_int(v_m_s * 100.0, lo, hi)


def cm_s_to_m_s(v_cm_s: float) -> float:
    return v_cm_s / 100.0


def heading_cdeg(heading_rad: float) -> int:
    """A heading for a centidegree field, 0..35999."""
    return clamp_int(math.degrees(heading_rad) % 360.0 * 100.0, 0, 35999)


def heading_deg(heading_rad: float) -> int:
    """A heading for a whole-degree field (VFR_HUD), 0..359."""
    return clamp_int(math.degrees(heading_rad) % 360.0, 0, 359)
