"""Trim points of the autopilot's own model, cached per target."""
from __future__ import annotations

from functools import lru_cache

from morph_core.airframe import Airframe
from morph_core.trim import Linearization, linearize


class TrimCache:
    """Linearizations keyed by the target rounded to 1 cm/s, 1 cm and 1e-6 in xi."""

    def __init__(self, airframe: Airframe, size: int = 256):
        self.airframe = airframe
        self._get = lru_cache(maxsize=size)(self._solve)

    def _solve(self, key: tuple[int, int, int]) -> Linearization:
        v_cm, h_cm, xi_u = key
        return linearize(self.airframe, v_cm / 100.0, h_cm / 100.0, xi_u / 1e6)

    def get(self, airspeed_m_s: float, alt_m: float, xi: float) -> Linearization:
        return self._get((round(airspeed_m_s * 100), round(alt_m * 100), round(xi * 1e6)))
