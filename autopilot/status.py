"""What the vehicle's parts share (as PX4's modules share ``vehicle_status``): arming, mode and home, and the
answer every command gets.

The commander (:class:`autopilot.vehicle.Vehicle`) writes :class:`VehicleStatus`; the navigator, the
failsafes and the telemetry read it.
"""

from __future__ import annotations

from dataclasses import dataclass

from morph_core.gcs_wire import MODE_NAMES, MODES

from .mission import Home

MANUAL, AUTO, RTL, LOITER, GUIDED = (MODES[n] for n in ("MANUAL", "AUTO", "RTL", "LOITER", "GUIDED"))


@dataclass
class Result:
    """A command's answer: ``ok``, else ``reason`` (one line a ground station shows)."""

    ok: bool
    reason: str = ""


@dataclass
class VehicleStatus:
    """Armed or not, the flight mode (ArduPlane numbers) and home (set when arming)."""

    armed: bool = False
    mode: int = LOITER
    home: Home | None = None

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))
