"""Flat-earth geodesy for the straight track flown by the longitudinal model."""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius


def offset_latlon_deg(lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Latitude and longitude (deg) of a point north_m / east_m from (lat0, lon0)."""
    lat_deg = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon_deg = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat_deg, lon_deg


def along_track_offset_m(distance_m: float, heading_rad: float) -> tuple[float, float]:
    """North and east offsets (m) of a distance flown along a constant heading."""
    return distance_m * math.cos(heading_rad), distance_m * math.sin(heading_rad)
