"""State estimate from the sim link: the sensors are trusted as they come.

The plant's sensors carry their own (configured) noise; this estimator only
converts and keeps the along-track position. It notices a restarted plant by
its run id (every step carries it) and keeps a flight clock that runs on
across restarts, so timed mission items never start over.
"""

from __future__ import annotations

from dataclasses import dataclass

from morph_core.longitudinal import I_H, I_V
from morph_core.simlink import ActuatorCommand, SimState


@dataclass(frozen=True)
class EstimatedState:
    time_s: float  # the plant's simulated time (starts again at 0 in a new plant run)
    x: tuple[float, float, float, float, float]  # [V, alpha, theta, q, h], SI
    lat_deg: float
    lon_deg: float
    heading_rad: float
    ground_speed_m_s: float
    climb_rate_m_s: float
    vel_ned_m_s: tuple[float, float, float]
    actuators: ActuatorCommand
    flight_time_s: float = 0.0  # simulated time of this flight, continuous across plant restarts

    @property
    def airspeed_m_s(self) -> float:
        return self.x[I_V]

    @property
    def alt_m(self) -> float:
        return self.x[I_H]


_new_object = object.__new__


class PassThroughEstimator:
    def __init__(self) -> None:
        self.last: EstimatedState | None = None
        self.restarts = 0
        self._run_id: int | None = None
        self._clock_offset_s = 0.0  # flight time minus plant time in this run

    def update(self, s: SimState) -> EstimatedState:
        t = s.time_us / 1e6
        run = s.plant.run_id if s.plant is not None else None
        if self.last is not None and run != self._run_id:
            self.restarts += 1
            self._clock_offset_s = self.last.flight_time_s - t  # the flight clock goes on from where it was
        self._run_id = run
        vel = s.vel_ned_m_s
        vn, ve, vd = vel
        # EstimatedState(...) equal in every way, filled directly instead of through the frozen
        # dataclass's ten object.__setattr__ calls (once per physics step)
        est = _new_object(EstimatedState)
        est.__dict__.update(
            time_s=t,
            x=s.state,
            lat_deg=s.lat_deg,
            lon_deg=s.lon_deg,
            heading_rad=s.heading_rad,
            ground_speed_m_s=(vn * vn + ve * ve) ** 0.5,
            climb_rate_m_s=-vd,
            vel_ned_m_s=vel,
            actuators=s.actuators,
            flight_time_s=t + self._clock_offset_s,
        )
        self.last = est
        return est

    def xi_now(self) -> float | None:
        """The span ratio ξ measured at the last step (None before the first)."""
        return None if self.last is None else self.last.actuators.xi
