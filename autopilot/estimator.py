"""State estimate from the sim link: the sensors are trusted as they come.

The plant's sensors carry their own (configured) noise; this estimator only
converts and keeps the along-track position. It detects a restarted plant
(time going backwards) so modes can re-initialize.
"""
from __future__ import annotations

from dataclasses import dataclass

from morph_core.simlink import ActuatorCommand, SimState


@dataclass(frozen=True)
class EstimatedState:
    time_s: float
    x: tuple[float, float, float, float, float]   # [V, alpha, theta, q, h], SI
    lat_deg: float
    lon_deg: float
    heading_rad: float
    ground_speed_m_s: float
    climb_rate_m_s: float
    vel_ned_m_s: tuple[float, float, float]
    actuators: ActuatorCommand

    @property
    def airspeed_m_s(self) -> float:
        return self.x[0]

    @property
    def alt_m(self) -> float:
        return self.x[4]


class PassThroughEstimator:
    def __init__(self) -> None:
        self.last: EstimatedState | None = None
        self.restarts = 0

    def update(self, s: SimState) -> EstimatedState:
        if self.last is not None and s.time_us / 1e6 < self.last.time_s:
            self.restarts += 1
        vn, ve, vd = s.vel_ned_m_s
        self.last = EstimatedState(
            time_s=s.time_us / 1e6, x=s.state, lat_deg=s.lat_deg, lon_deg=s.lon_deg,
            heading_rad=s.heading_rad, ground_speed_m_s=(vn * vn + ve * ve) ** 0.5,
            climb_rate_m_s=-vd, vel_ned_m_s=s.vel_ned_m_s, actuators=s.actuators)
        return self.last
