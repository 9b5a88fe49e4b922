"""Controllers behind one interface, chosen by the CTRL_TYPE parameter."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

from morph_core.simlink import ActuatorCommand
from morph_core.trim import TrimPoint


@dataclass(frozen=True)
class FlightTarget:
    """What modes and missions ask for: an airspeed and an altitude (SI).

    ``span`` pins the morphing ratio (manual span command); None lets the
    controller choose (a fixed-span controller then uses its own setting).
    """

    airspeed_m_s: float
    alt_m: float
    span: float | None = None


@runtime_checkable
class Controller(Protocol):
    """One control law. ``command`` is called once per physics step with the
    estimated state [V, alpha, theta, q, h] (SI, index-map order)."""

    name: str

    def set_target(self, target: FlightTarget) -> TrimPoint:
        """Re-trim for a new target; raises TrimError when none exists."""

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """Actuator demand for state x (unsaturated: the vehicle applies limits)."""

    def stats(self) -> dict:
        """Counters and timings for telemetry and benchmarks."""
