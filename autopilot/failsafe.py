"""The failsafes: a silent plant, a silent ground station, a state that is not finite.

- Plant: armed, a sim link silent for FS_PLANT_TIMEOUT (wall clock) sets the plant failsafe; the loop then
  holds the trim outputs and re-sends them (in lockstep that restarts a plant that comes back). The next
  step clears it. Disarmed, the plant counts as alive while it sends its 1 Hz heartbeats.
- GCS (as in ArduPlane: off by default, FS_GCS_ENABL 1): armed, a ground station heard before and then
  silent for FS_GCS_TIMEOUT asks for RTL (unless in RTL or MANUAL already); its heartbeat clears it.
- State: a step whose state is not finite is not given to the controller; the trim is held (said once).

The wall clock comes in as ``now`` (and ``clock`` for the pre-arm check): nothing here changes a lockstep
flight, which never loses the plant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .estimator import PassThroughEstimator
from .events import VehicleEvents
from .params import ParamStore
from .status import MANUAL, RTL, VehicleStatus

PLANT_IDLE_TIMEOUT_S = 3.0  # disarmed, the plant only sends 1 Hz heartbeats


class Failsafes:
    """``plant_failsafe`` and ``gcs_failsafe`` with the sim link's wall-clock times they are judged on."""

    def __init__(
        self,
        params: ParamStore,
        status: VehicleStatus,
        estimator: PassThroughEstimator,
        events: VehicleEvents,
        clock: Callable[[], float],
    ):
        self.params, self.status, self.estimator, self.events, self.clock = params, status, estimator, events, clock
        self.plant_failsafe = False
        self.gcs_failsafe = False
        self.last_step_wall: float | None = None
        self.last_any_plant_wall: float | None = None
        self._bad_state = False

    def plant_heard(self, now: float, step: bool) -> None:
        """The plant sent something (``step``: a whole physics step) at wall time ``now``."""
        self.last_any_plant_wall = now
        if step:
            self.last_step_wall = now

    def arming(self, now: float) -> None:
        """Armed at wall time ``now``: the plant failsafe counts from here (the first step is still to come)."""
        self.last_step_wall = now

    def plant_back(self) -> None:
        """A step arrived: the plant failsafe, if set, is over."""
        if self.plant_failsafe:
            self.plant_failsafe = False
            self.events.say(mavlink.MAV_SEVERITY_NOTICE, "Plant data back: failsafe cleared")

    def plant_alive(self, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        armed = self.status.armed
        limit = self.params.get("FS_PLANT_TIMEOUT") if armed else PLANT_IDLE_TIMEOUT_S
        last = self.last_step_wall if armed else self.last_any_plant_wall
        return last is not None and now - last <= limit and self.estimator.last is not None

    def state_finite(self, x: Sequence[float]) -> bool:
        """Whether the controller may be given ``x``; the first of a run of bad states is said."""
        for v in x:
            if not math.isfinite(v):
                break
        else:
            self._bad_state = False
            return True
        if not self._bad_state:
            self.events.say(mavlink.MAV_SEVERITY_ERROR, "Non-finite state from the plant: holding trim")
        self._bad_state = True
        return False

    def check(self, now: float, last_gcs_heartbeat: float | None) -> bool:
        """Judge both failsafes at wall time ``now``; True when the GCS failsafe asks for RTL now.

        The plant failsafe always; the GCS failsafe only with FS_GCS_ENABL set and only once a ground
        station has been heard."""
        if self.status.armed and not self.plant_failsafe and not self.plant_alive(now):
            self.plant_failsafe = True
            self.events.say(mavlink.MAV_SEVERITY_CRITICAL, "Plant silent: failsafe, holding trim outputs")
        if not int(self.params.get("FS_GCS_ENABL")):
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.events.say(mavlink.MAV_SEVERITY_NOTICE, "GCS failsafe off")
            return False
        if not self.status.armed or last_gcs_heartbeat is None:
            return False
        silent = now - last_gcs_heartbeat > self.params.get("FS_GCS_TIMEOUT")
        if silent and not self.gcs_failsafe:
            self.gcs_failsafe = True
            if self.status.mode not in (RTL, MANUAL):
                self.events.say(mavlink.MAV_SEVERITY_CRITICAL, "GCS link lost: RTL")
                return True
            self.events.say(mavlink.MAV_SEVERITY_CRITICAL, f"GCS link lost: staying in {self.status.mode_name}")
        elif not silent and self.gcs_failsafe:
            self.gcs_failsafe = False
            self.events.say(mavlink.MAV_SEVERITY_NOTICE, "GCS link back")
        return False
