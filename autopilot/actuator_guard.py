"""The actuator monitor wired into the vehicle: what a stuck, slow or pinned span changes in the step.

:class:`~autopilot.actuators.ActuatorMonitor` judges whether the actuators follow their commands; this part
gives it what it judges (each step's saturated command and the measured positions), carries out what it finds
(the step pipeline re-targets the controller for a span held where it is stuck, or frees it again), takes the
actuators' mean offset out of the step's command (:mod:`~autopilot.actuator_bias`, ACT_BIAS_TAU) and lays the
stuck span's probe over it. As PX4's ``failure_detector`` feeds the commander, it sits beside
the other parts of :class:`~autopilot.vehicle.Vehicle` and shares their ``pipeline`` and ``events``.

Only simulated time enters: a lockstep flight repeats exactly.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.simlink import ActuatorCommand

from .actuator_bias import ActuatorBias
from .actuators import STATE_ELEVATOR, STATE_PINNED, STATE_SLOW, STATE_STUCK, STATE_THROTTLE, ActuatorMonitor
from .estimator import EstimatedState
from .events import VehicleEvents
from .params import ParamStore
from .pipeline import StepPipeline

#: the monitor's findings (ACT_STATE bits) that make a channel's offset a fault
_FINDING_BITS = (
    ("elevator", STATE_ELEVATOR),
    ("throttle", STATE_THROTTLE),
    ("span", STATE_PINNED | STATE_STUCK | STATE_SLOW),
)


class ActuatorGuard:
    """``monitor`` (reading and writing ACT_* of ``params``) over the commands of ``pipeline``, saying what it
    finds through ``events``."""

    def __init__(self, params: ParamStore, pipeline: StepPipeline, events: VehicleEvents):
        self.pipeline, self.events = pipeline, events
        self.monitor = ActuatorMonitor(params, events.say, self._hold_span)
        self.bias = ActuatorBias(params.get)

    def span_pinned(self, xi: float | None) -> None:
        """A command pinned the span at ξ = ``xi`` (None: released); the monitor says so."""
        self.monitor.span_pinned(xi)

    def observe(self, est: EstimatedState) -> None:
        """One step: the command the last step sent against where the actuators were during it."""
        m = self.monitor
        m.observe(est.time_s, self.pipeline.last_command, est.actuators)
        faulty: tuple[str, ...] = ()
        if m.state or m.probe is not None:
            faulty = tuple(name for name, bits in _FINDING_BITS if m.state & bits)
            if m.probe is not None:
                faulty += ("span",)
        self.bias.observe(est.time_s, m.channels.models, est.actuators, faulty)

    def probing(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """``cmd`` less the actuators' estimated offsets and, while the stuck span's probe runs (does it follow
        again?), with the probe's span, saturated; ``cmd`` itself when neither applies."""
        sent = self.bias.remove(cmd)
        probe = self.monitor.probe
        if probe is not None:
            sent = ActuatorCommand(sent.elevator_rad, sent.throttle_pct, probe)
        return cmd if sent is cmd else self.pipeline.saturate(sent)

    def _hold_span(self, xi: float | None) -> None:
        """The monitor found the span stuck at ξ = ``xi`` (None: it follows again): the designs fly it there."""
        why = self.pipeline.hold_span(xi)
        if why:
            self.events.say(mavlink.MAV_SEVERITY_WARNING, f"no design for the span at {xi:.2f}: {why}")
