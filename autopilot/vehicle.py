"""The vehicle: the commander (arming, modes) and the control step over its parts.

As PX4 splits commander, navigator and the controllers, the vehicle is made of parts that each own one
job and share :class:`~autopilot.status.VehicleStatus` (docs/architecture.md, "The vehicle and its parts"):

- :class:`~autopilot.estimator.PassThroughEstimator`: the state from each sim-link step;
- :class:`~autopilot.navigator.Navigator`: the targets of each mode, GUIDED changes, missions;
- :class:`~autopilot.failsafe.Failsafes`: silent plant, silent ground station, non-finite state;
- :class:`~autopilot.pipeline.StepPipeline`: reference shaping, the controller, excitation, saturation;
- :class:`~autopilot.controller_slot.ControllerSlot`: which controller the pipeline flies;
- :class:`~autopilot.actuator_guard.ActuatorGuard`: the actuator monitor, a stuck span's designs and probe;
- :class:`~autopilot.arming.ArmingChecks`, :class:`~autopilot.sticks.Sticks`: the pre-arm checks, the sticks;
- :class:`~autopilot.events.VehicleEvents`: what the vehicle says, queued for the loop to send.

No sockets here: the loop feeds sim-link steps and wall-clock ticks in; GCS services call the command
methods, each answering a Result; what ground stations read is owned by the part each property names.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.airframe import Airframe
from morph_core.gcs_wire import MODE_NAMES
from morph_core.simlink import ActuatorCommand, SimState

from .actuator_guard import ActuatorGuard
from .arming import ArmingChecks
from .controller_slot import ControllerSlot
from .controllers import Registration, build_controller  # noqa: F401  (build_controller: re-exported for callers)
from .estimator import PassThroughEstimator
from .events import VehicleEvents
from .failsafe import Failsafes
from .mission import Home, MissionStore
from .navigator import Navigator
from .params import ParamStore
from .pipeline import Excitation, ReferenceShaper, Saturation, StepPipeline
from .shaping import ReferenceSelect
from .status import AUTO, GUIDED, LOITER, MANUAL, RTL, Result, VehicleStatus  # noqa: F401  (the mode numbers)
from .sticks import Sticks

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force


class Vehicle:
    """One vehicle on ``airframe`` (its own file) with ``params`` and ``missions``, flying ``model``.

    ``external``: the controller named at start, flown with CTRL_TYPE -1; ``reference``: the reference
    stage (default :class:`~autopilot.shaping.ReferenceSelect`: REF_MODE's); ``clock``: the wall clock of the
    pre-arm check."""

    def __init__(
        self,
        airframe: Airframe,
        params: ParamStore,
        missions: MissionStore,
        *,
        model=None,
        events: VehicleEvents | None = None,
        clock: Callable[[], float] = time.monotonic,
        external: Registration | None = None,
        reference: ReferenceShaper | None = None,
    ):
        self.airframe, self.params, self.missions, self.clock = airframe, params, missions, clock
        self.events = events if events is not None else VehicleEvents()
        mode = int(params.get("INITIAL_MODE"))
        self.status = VehicleStatus(mode=mode if mode in MODE_NAMES else LOITER)
        self.estimator = PassThroughEstimator()
        shaper = reference if reference is not None else ReferenceSelect(params.get, airframe)
        self.pipeline = StepPipeline(None, Saturation(params.get), excitation=Excitation(params.get), reference=shaper)
        self.slot = ControllerSlot(
            params, airframe, model, self.pipeline, self.events, external, xi_now=self.estimator.xi_now
        )
        self.actuators = ActuatorGuard(params, self.pipeline, self.events)
        self.nav = Navigator(params, missions, self.status, self.estimator, self.pipeline, self.events)
        self.failsafes = Failsafes(params, self.status, self.estimator, self.events, clock)
        self.checks = ArmingChecks(params, self.status, self.failsafes, self.pipeline, missions, self.nav)
        self.sticks = Sticks(params)

    # --- read by the services and the telemetry; owned by the parts ----------------------
    armed = property(lambda self: self.status.armed)
    mode = property(lambda self: self.status.mode)
    mode_name = property(lambda self: self.status.mode_name)
    home = property(lambda self: self.status.home)
    state = property(lambda self: self.estimator.last)
    controller = property(lambda self: self.pipeline.controller)
    target = property(lambda self: self.pipeline.target)
    last_command = property(lambda self: self.pipeline.last_command)
    model = property(lambda self: self.slot.model)
    guided = property(lambda self: self.nav.guided)
    xi_override = property(lambda self: self.nav.xi_override)
    runner = property(lambda self: self.nav.runner)
    mission_current = property(lambda self: self.nav.mission_current)
    mission_complete = property(lambda self: self.nav.mission_complete)
    plant_failsafe = property(lambda self: self.failsafes.plant_failsafe)
    gcs_failsafe = property(lambda self: self.failsafes.gcs_failsafe)
    manual = property(lambda self: self.sticks.command)  # the last sticks, elevator rad and throttle %
    pilot_input_heard = property(lambda self: self.sticks.heard)  # RC_CHANNELS reports them from then on

    # --- what the parts answer themselves, as the services and the loop call it ----------
    set_target = property(lambda self: self.nav.set_target)
    change_speed = property(lambda self: self.nav.change_speed)
    change_altitude = property(lambda self: self.nav.change_altitude)
    set_mission_current = property(lambda self: self.nav.set_mission_current)
    mission_replaced = property(lambda self: self.nav.mission_replaced)
    distance_to_nav_point_m = property(lambda self: self.nav.distance_to_nav_point_m)
    plant_alive = property(lambda self: self.failsafes.plant_alive)
    set_model = property(lambda self: self.slot.set_model)  # a new learned model, between two steps
    after_command = property(lambda self: self.pipeline.after_command)  # the command is out
    safe_command = property(lambda self: self.pipeline.hold)  # what to hold while the plant is silent
    prearm_failure = property(lambda self: self.checks.failure)  # the first pre-arm check failing now, or ""
    manual_input = property(lambda self: self.sticks.input)  # the pilot's sticks, as fractions of travel

    # --- commands (from GCS services) -------------------------------------
    def set_span(self, xi: float | None) -> Result:
        """Manual span command to ξ = ``xi`` (DO_SET_ACTUATOR, DO_SET_SERVO; None releases it): the navigator
        pins it in the target, the designs fly it as it is, the actuator monitor says so."""
        result = self.nav.set_span(xi)
        if result.ok:
            self.actuators.span_pinned(xi)
        return result

    def arm(self, force: bool = False) -> Result:
        if self.armed:
            return Result(True)
        ok = self.checks.may_arm(force)
        if not ok.ok:
            return ok
        s = self.state
        if s is not None:
            self.status.home = Home(s.lat_deg, s.lon_deg, s.alt_m, s.heading_rad)
        self.status.armed = True
        self.failsafes.arming(self.clock())
        self.nav.enter(self.mode)
        self.events.say(mavlink.MAV_SEVERITY_INFO, f"Armed in {self.mode_name}")
        return Result(True)

    def disarm(self, force: bool = False) -> Result:
        if not self.armed:
            return Result(True)
        if not force:
            return Result(False, "Disarm refused in flight (force with param2 = 21196)")
        self.status.armed = False
        self.nav.stop_mission()
        self.events.say(mavlink.MAV_SEVERITY_WARNING, "Disarmed in flight (forced)")
        return Result(True)

    def set_mode(self, mode: int) -> Result:
        if mode not in MODE_NAMES:
            return Result(False, f"unknown mode {mode}")
        if mode == AUTO and len(self.missions.items) < 2:
            return Result(False, "AUTO needs a mission")
        if self.armed:
            ok = self.nav.enter(mode)
            if not ok.ok:
                return ok
        self.status.mode = mode
        self.nav.leave(mode)
        self.events.say(mavlink.MAV_SEVERITY_INFO, f"Mode {self.mode_name}")
        return Result(True)

    def mission_start(self, first: int) -> Result:
        if len(self.missions.items) < 2:
            return Result(False, "no mission")
        self.nav.choose_item(first)  # fly from the item asked for
        if self.mode != AUTO:
            return self.set_mode(AUTO)
        return self.nav.start_mission(self.nav.mission_current) if self.armed else Result(True)

    def reposition(
        self, lat_deg: float, lon_deg: float, alt_m: float | None, airspeed_m_s: float | None, change_mode: bool
    ) -> Result:
        """DO_REPOSITION (:meth:`Navigator.reposition`), switching to GUIDED with ``change_mode``."""
        return self.nav.reposition(lat_deg, lon_deg, alt_m, airspeed_m_s, change_mode, lambda: self.set_mode(GUIDED))

    # --- the control step ---------------------------------------------------
    def on_plant_message(self, now: float) -> None:
        self.failsafes.plant_heard(now, step=False)

    def on_step(self, sim: SimState, now: float) -> ActuatorCommand | None:
        """One physics step arrived: estimate, follow the mission, run the mode; the command (None if disarmed)."""
        self.failsafes.plant_heard(now, step=True)
        if sim.plant is not None:
            self.slot.set_lockstep(sim.plant.lockstep)
        restarts = self.estimator.restarts
        est = self.estimator.update(sim)
        if self.estimator.restarts != restarts:
            self.events.say(mavlink.MAV_SEVERITY_WARNING, "Plant restarted (new run)")
        self.failsafes.plant_back()
        if not self.armed:
            return None
        self.nav.follow(est)
        if self.mode == MANUAL:
            return self.pipeline.saturate(self.sticks.manual_command(est, self.nav.xi_override))
        self.actuators.observe(est)
        if not self.failsafes.state_finite(est.x):
            return self.pipeline.hold()
        return self.actuators.probing(self.pipeline.step(est.x, est.time_s))  # a stuck span's probe laid over

    # --- failsafes (wall clock) -------------------------------------------
    def check_failsafes(self, now: float, last_gcs_heartbeat: float | None) -> None:
        """Judge the failsafes (:meth:`Failsafes.check`); RTL when the GCS failsafe asks for it."""
        if self.failsafes.check(now, last_gcs_heartbeat):
            self.set_mode(RTL)
