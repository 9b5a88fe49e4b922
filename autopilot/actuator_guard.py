"""The actuator monitor wired into the vehicle: what a stuck, slow or pinned span changes in the step.

:class:`~autopilot.actuators.ActuatorMonitor` judges whether the actuators follow their commands; this part
gives it what it judges (each step's saturated command and the measured positions), carries out what it finds
(the step pipeline re-targets the controller for a span held where it is stuck, or frees it again) and lays the
stuck span's probe over the step's command. As PX4's ``failure_detector`` feeds the commander, it sits beside
the other parts of :class:`~autopilot.vehicle.Vehicle` and shares their ``pipeline`` and ``events``.

Only simulated time enters: a lockstep flight repeats exactly.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.simlink import ActuatorCommand

from .actuators import ActuatorMonitor
from .estimator import EstimatedState
from .events import VehicleEvents
from .params import ParamStore
from .pipeline import StepPipeline


class ActuatorGuard:
    """``monitor`` (reading and writing ACT_* of ``params``) over the commands of ``pipeline``, saying what it
    finds through ``events``."""

    def __init__(self, params: ParamStore, pipeline: StepPipeline, events: VehicleEvents):
        self.pipeline, self.events = pipeline, events
        self.monitor = ActuatorMonitor(params, events.say, self._hold_span)

    def span_pinned(self, xi: float | None) -> None:
        """A command pinned the span at ξ = ``xi`` (None: released); the monitor says so."""
        self.monitor.span_pinned(xi)

    def observe(self, est: EstimatedState) -> None:
        """One step: the command the last step sent against where the actuators were during it."""
        self.monitor.observe(est.time_s, self.pipeline.last_command, est.actuators)

    def probing(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """``cmd``, or, while the stuck span's probe runs (does it follow again?), ``cmd`` with the probe's
        span, saturated."""
        probe = self.monitor.probe
        if probe is None:
            return cmd
        return self.pipeline.saturate(ActuatorCommand(cmd.elevator_rad, cmd.throttle_pct, probe))

    def _hold_span(self, xi: float | None) -> None:
        """The monitor found the span stuck at ξ = ``xi`` (None: it follows again): the designs fly it there."""
        why = self.pipeline.hold_span(xi)
        if why:
            self.events.say(mavlink.MAV_SEVERITY_WARNING, f"no design for the span at {xi:.2f}: {why}")
