"""Where the vehicle flies, mode by mode (PX4's navigator): the setpoints the controller is given.

- LOITER holds the airspeed and altitude of the moment it was entered; RTL flies AIRSPEED_CRUISE at
  home's altitude; GUIDED flies the target a ground station set (DO_CHANGE_SPEED, DO_CHANGE_ALTITUDE,
  DO_REPOSITION, whose point is flown to along the track); AUTO runs the stored mission
  (:class:`autopilot.mission.MissionRunner`): its items set the targets, each reached item is reported.
- Every target is checked against AIRSPEED_MIN..AIRSPEED_MAX and ALT_MIN..ALT_MAX and takes the manual
  span command (DO_SET_ACTUATOR) when it pins none; the step pipeline then makes it active (a trim).

The commander (:class:`autopilot.vehicle.Vehicle`) switches modes and arms; the navigator reads that from
the shared :class:`~autopilot.status.VehicleStatus` and answers each request with a Result.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.errors import TrimError

from .controllers import FlightTarget
from .estimator import EstimatedState, PassThroughEstimator
from .events import VehicleEvents
from .mission import MissionRunner, MissionStore, TargetLimits, Targets, target_problem
from .params import ParamStore
from .pipeline import StepPipeline
from .status import AUTO, GUIDED, LOITER, MANUAL, RTL, Result, VehicleStatus


class Navigator:
    """The mode targets, the GUIDED target and point, the manual span and the mission's progress."""

    def __init__(
        self,
        params: ParamStore,
        missions: MissionStore,
        status: VehicleStatus,
        estimator: PassThroughEstimator,
        pipeline: StepPipeline,
        events: VehicleEvents,
    ):
        self.params, self.missions, self.status = params, missions, status
        self.estimator, self.pipeline, self.events = estimator, pipeline, events
        self.guided: FlightTarget | None = None
        self.xi_override: float | None = None
        self.runner: MissionRunner | None = None
        self.mission_current = 1
        self.mission_complete = False  # the last run reached its end: AUTO starts it again
        self._force_resume = False  # an item was chosen (set current, MISSION_START): AUTO starts there
        self.nav_point: tuple[float, float] | None = None  # a DO_REPOSITION's (lat, lon), deg

    @property
    def target(self) -> FlightTarget | None:
        """The active target (the one the controller is trimmed for)."""
        return self.pipeline.target

    @property
    def state(self) -> EstimatedState | None:
        return self.estimator.last

    # --- setpoints -----------------------------------------------------------------------
    def checked(self, target: FlightTarget) -> FlightTarget:
        """``target`` within the airspeed and altitude limits, with the manual span; TrimError if outside."""
        why = target_problem(target.airspeed_m_s, target.alt_m, TargetLimits.from_params(self.params))
        if why:
            raise TrimError(why)
        if target.xi is None and self.xi_override is not None:
            target = replace(target, xi=self.xi_override)
        return target

    def set_target(self, target: FlightTarget) -> Result:
        """Make ``target`` active: checked, then a new trim (cached) and the controller re-targeted."""
        try:
            self.pipeline.set_target(self.checked(target))
        except TrimError as exc:
            return Result(False, str(exc))
        return Result(True)

    def current_targets(self) -> FlightTarget | None:
        s = self.state
        return None if s is None else FlightTarget(s.airspeed_m_s, s.alt_m)

    def mode_target(self, mode: int) -> FlightTarget | None:
        if mode == LOITER:
            return self.current_targets()
        if mode == GUIDED:
            return self.guided or self.current_targets()
        if mode == RTL:
            home, s = self.status.home, self.state
            home_alt = home.alt_m if home else (s.alt_m if s else None)
            return None if home_alt is None else FlightTarget(self.params.get("AIRSPEED_CRUISE"), home_alt)
        if mode == AUTO:
            return self.target or self.current_targets()
        return None

    def enter(self, mode: int) -> Result:
        """Fly ``mode``'s target from now on (AUTO: the mission, resumed or from item 1)."""
        if mode == MANUAL:
            self.runner = None
            return Result(True)
        if mode == AUTO:
            restart = not self._force_resume and (self.mission_complete or int(self.params.get("MIS_RESTART")) == 1)
            return self.start_mission(1 if restart else self.mission_current)
        self.runner = None
        target = self.mode_target(mode)
        if target is None:
            return Result(False, "no state yet")
        return self.set_target(target)

    def leave(self, mode: int) -> None:
        """``mode`` is the new one: a reposition's point belongs to GUIDED only."""
        if mode != GUIDED:
            self.nav_point = None

    # --- the mission ---------------------------------------------------------------------
    def start_mission(self, first: int) -> Result:
        items = self.missions.items
        if len(items) < 2:
            return Result(False, "AUTO needs a mission")
        start = self.target or self.current_targets()
        if start is None or self.status.home is None:
            return Result(False, "no state yet")
        first = first if 1 <= first < len(items) else 1
        self.runner = MissionRunner(
            items, self.status.home, Targets(start.airspeed_m_s, start.alt_m), self.params.get("WP_ALT_ACCEPT"), first
        )
        self.mission_current = self.runner.current
        self.mission_complete = self._force_resume = False
        return Result(True)

    def stop_mission(self) -> None:
        """Disarmed: no mission runs (the next AUTO resumes or restarts it as MIS_RESTART says)."""
        self.runner = None

    def choose_item(self, first: int) -> None:
        """The next AUTO (MISSION_START) flies from item ``first``."""
        self.mission_current = first if first >= 1 else 1
        self.mission_complete, self._force_resume = False, True

    def set_mission_current(self, seq: int) -> Result:
        if not 0 <= seq < len(self.missions.items):
            return Result(False, f"no mission item {seq}")
        self.mission_current = max(1, seq)
        self.mission_complete, self._force_resume = False, True  # AUTO resumes there, as ArduPlane does
        if self.status.mode == AUTO and self.status.armed:
            return self.start_mission(self.mission_current)
        return Result(True)

    def mission_replaced(self) -> None:
        """A new (or no) mission is stored. One being flown goes on at the same item number; otherwise
        the next AUTO starts the new mission from item 1."""
        if self.runner is not None:
            if len(self.missions.items) < 2:
                self.runner = None
                self.mission_current, self.mission_complete = 1, False
                self.events.say(mavlink.MAV_SEVERITY_WARNING, "Mission cleared: holding targets")
            else:
                self.start_mission(min(self.mission_current, len(self.missions.items) - 1))
        else:
            self.mission_current, self.mission_complete = 1, False

    def follow(self, est: EstimatedState) -> None:
        """One step of the mission being flown (if any): items reached, its targets made active."""
        runner = self.runner
        if runner is None:
            return
        for seq in runner.update(est.flight_time_s, est.alt_m, est.lat_deg, est.lon_deg):
            self.events.reached(seq)
        self.mission_current = runner.current if not runner.finished else len(self.missions.items) - 1
        t, target = runner.targets, self.target
        if target is None or t.airspeed_m_s != target.airspeed_m_s or t.alt_m != target.alt_m:
            ok = self.set_target(FlightTarget(t.airspeed_m_s, t.alt_m))
            if not ok.ok:
                self.events.say(mavlink.MAV_SEVERITY_ERROR, f"mission target refused: {ok.reason}")
                # hold what is flown; before any target that is the state the mission started from
                held = self.target or FlightTarget(est.airspeed_m_s, est.alt_m)
                if self.target is None:
                    self.set_target(held)
                runner.targets = Targets(held.airspeed_m_s, held.alt_m)
        if runner.finished and not runner.announced:
            runner.announced = True
            self.mission_complete = True
            self.events.say(mavlink.MAV_SEVERITY_INFO, "Mission complete: holding last targets")

    # --- GUIDED ---------------------------------------------------------------------------
    def _change_base(self) -> FlightTarget | None:
        """What a speed or altitude change modifies: on the ground the pending GUIDED target
        (so speed then altitude keeps both), in flight the active one."""
        return (None if self.status.armed else self.guided) or self.target or self.current_targets()

    def change_speed(self, airspeed_m_s: float) -> Result:
        base = self._change_base()
        if base is None:
            return Result(False, "no state yet")
        return self._change(FlightTarget(airspeed_m_s, base.alt_m, base.xi))

    def change_altitude(self, alt_m: float) -> Result:
        base = self._change_base()
        if base is None:
            return Result(False, "no state yet")
        return self._change(FlightTarget(base.airspeed_m_s, alt_m, base.xi))

    def _change(self, target: FlightTarget) -> Result:
        try:
            self.checked(target)
        except TrimError as exc:
            return Result(False, str(exc))
        if self.status.armed and self.status.mode in (GUIDED, AUTO, LOITER):
            ok = self.set_target(target)
            if not ok.ok:
                return ok
            if self.runner is not None:
                self.runner.targets = Targets(target.airspeed_m_s, target.alt_m)
        self.guided = target
        return Result(True)

    def reposition(
        self,
        lat_deg: float,
        lon_deg: float,
        alt_m: float | None,
        airspeed_m_s: float | None,
        change_mode: bool,
        enter_guided: Callable[[], Result],
    ) -> Result:
        """DO_REPOSITION on the straight track: the altitude (None keeps it) and airspeed become the
        GUIDED target, and the point, like a mission waypoint's, is flown to along the track (its
        projection is passed; the heading is kept). Everything is checked before ``enter_guided``
        (the commander's mode change) is asked."""
        if self.status.mode != GUIDED and not change_mode:
            return Result(False, "DO_REPOSITION: not in GUIDED (set param2 bit 0 to switch)")
        base = self._change_base()
        if base is None:
            return Result(False, "no state yet")
        target = FlightTarget(
            airspeed_m_s if airspeed_m_s is not None else base.airspeed_m_s,
            alt_m if alt_m is not None else base.alt_m,
            base.xi,
        )
        try:
            self.checked(target)
        except TrimError as exc:
            return Result(False, str(exc))
        if self.status.mode == GUIDED:
            ok = self._change(target)
        else:
            old = self.guided
            self.guided = target
            ok = enter_guided()  # no mode change if the target cannot be trimmed
            if not ok.ok:
                self.guided = old
        if ok.ok:
            self.nav_point = (lat_deg, lon_deg)
        return ok

    def distance_to_nav_point_m(self) -> float | None:
        """Along-track distance still to go to the point being flown to (AUTO waypoint, GUIDED
        reposition), 0 once passed; None without one."""
        s, home = self.state, self.status.home
        if s is None or home is None or not self.status.armed:
            return None
        point = None
        if self.status.mode == AUTO and self.runner is not None and not self.runner.finished:
            items = self.missions.items
            item = items[self.runner.current] if self.runner.current < len(items) else None
            if item is not None and item.command == mavlink.MAV_CMD_NAV_WAYPOINT and (item.x or item.y):
                point = (item.lat_deg, item.lon_deg)
        elif self.status.mode == GUIDED:
            point = self.nav_point
        if point is None:
            return None
        return max(0.0, home.along_track_m(*point) - home.along_track_m(s.lat_deg, s.lon_deg))

    def set_span(self, xi: float | None) -> Result:
        """Manual span command (DO_SET_ACTUATOR) to ξ = ``xi``; None releases it."""
        if xi is not None and not (math.isfinite(xi) and 0.0 <= xi <= 1.0):
            return Result(False, "span must be in [0, 1]")
        old = self.xi_override
        self.xi_override = xi
        if self.status.armed and self.target is not None and self.status.mode != MANUAL:
            ok = self.set_target(replace(self.target, xi=xi))
            if not ok.ok:
                self.xi_override = old
                return ok
        return Result(True)
