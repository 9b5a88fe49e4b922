"""Trim points of the autopilot's own model, cached per target; the one interface of a trim source."""

from __future__ import annotations

from functools import lru_cache
from typing import Protocol, runtime_checkable

from morph_core.airframe import Airframe
from morph_core.trim import Linearization, linearize

TRIM_SOURCES = ("airframe", "learned")  # parameter TRIM_SRC: 0, 1


@runtime_checkable
class TrimSource(Protocol):
    """Where a controller takes a target's equilibrium and Jacobians from.

    ``kind`` is "airframe" (the autopilot's file) or "learned" (the learned model's own trim,
    :class:`autopilot.learned_trim.LearnedTrimCache`); ``airframe`` is the file either way (its
    g(x) is the known input matrix); ``get`` raises TrimError when the target has no trim.
    """

    kind: str
    airframe: Airframe

    def get(self, airspeed_m_s: float, alt_m: float, xi: float) -> Linearization: ...

    def with_model(self, model) -> TrimSource: ...


class TrimCache:
    """Linearizations keyed by the target rounded to 1 cm/s, 1 cm and 1e-6 in xi."""

    kind = "airframe"

    def __init__(self, airframe: Airframe, size: int = 256):
        self.airframe = airframe
        self._get = lru_cache(maxsize=size)(self._solve)

    def _solve(self, key: tuple[int, int, int]) -> Linearization:
        v_cm, h_cm, xi_u = key
        return linearize(self.airframe, v_cm / 100.0, h_cm / 100.0, xi_u / 1e6)

    def get(self, airspeed_m_s: float, alt_m: float, xi: float) -> Linearization:
        return self._get((round(airspeed_m_s * 100), round(alt_m * 100), round(xi * 1e6)))

    def with_model(self, model) -> TrimCache:
        """The airframe's trims do not depend on the learned model."""
        return self
