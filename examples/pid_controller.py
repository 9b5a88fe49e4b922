"""An outside controller: a cascaded PD autopilot of the classical kind, at a fixed span.

Nothing here is installed or registered: the vehicle, the SITL and the benchmarks load it from its path,

    morph-autopilot --controller examples/pid_controller.py:CascadedPd
    morph-gcs sitl --controller examples/pid_controller.py:CascadedPd

(or as ``module:Class`` from ``sys.path``, or as an entry point of the ``morph_sitl.controllers`` group of
an installed distribution: docs/controllers-api.md).

The law, about the trim of the active target (x_e, u_e) on the autopilot's airframe file:

    theta_sp = theta_e - K_H (h - h_e), within +-THETA_SP_MAX_RAD of theta_e
    elevator = elevator_e + K_THETA (theta - theta_sp) + K_Q q        (+ elevator: nose down)
    throttle = throttle_e - K_V (V - V_e) - K_HV (h - h_e)
    span     = the trim's (GAME_XI_E, or the span a target pins)

The gains are hand-tuned on the paper's scenario; they are an example of the interface, not a design.
"""

from __future__ import annotations

from collections.abc import Sequence

from autopilot.controllers import ControllerBase, ControllerContext, FlightTarget
from morph_core.longitudinal import STATE_NAMES
from morph_core.simlink import ActuatorCommand
from morph_core.trim import TrimPoint

V, THETA, Q, H = (STATE_NAMES.index(n) for n in ("V", "theta", "q", "h"))
K_H = 0.02  # rad of pitch set point per m of altitude error
THETA_SP_MAX_RAD = 0.1  # the pitch set point stays within this of the trim's pitch
K_THETA = 3.0  # rad of elevator per rad of pitch error
K_Q = 1.0  # rad of elevator per rad/s of pitch rate
K_V = 15.0  # % of throttle per m/s of airspeed error
K_HV = 2.0  # % of throttle per m of altitude error


class CascadedPd(ControllerBase):
    """Pitch-on-elevator with an altitude outer loop, airspeed (and height) on throttle, the span held."""

    name = "cascaded_pd"

    def __init__(self, context: ControllerContext):
        self.trims = context.trims  # the autopilot's airframe file: the feed-forward of every target
        self.span = context.param("GAME_XI_E")
        self.steps = 0

    def set_target(self, target: FlightTarget) -> TrimPoint:
        xi = self.span if target.span is None else target.span
        self.trim = self.trims.get(target.airspeed_m_s, target.alt_m, xi).trim  # TrimError: the target is refused
        return self.trim

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        t = self.trim
        assert t is not None  # the vehicle sets a target before the first command
        dh = x[H] - t.alt_m
        theta_sp = t.theta_rad + max(-THETA_SP_MAX_RAD, min(THETA_SP_MAX_RAD, -K_H * dh))
        self.steps += 1
        return ActuatorCommand(
            t.elevator_rad + K_THETA * (x[THETA] - theta_sp) + K_Q * x[Q],
            t.throttle_pct - K_V * (x[V] - t.airspeed_m_s) - K_HV * dh,
            t.xi,
        )

    def stats(self) -> dict:
        return {"controller": self.name, "steps": self.steps, "fallbacks": 0}
