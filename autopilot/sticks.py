"""The pilot's sticks: what MANUAL flies (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE) and RC_CHANNELS reports.

The vehicle's part for the manual inputs, as PX4's ``manual_control`` turns a ground station's sticks into
setpoints: it keeps the last sticks in actuator units (elevator rad, throttle %) and makes MANUAL's command
from them. The span is not on a stick: MANUAL holds the manual span command, else the span where it is.
"""

from __future__ import annotations

import math

from morph_core.simlink import ActuatorCommand

from .estimator import EstimatedState
from .params import ParamStore


class Sticks:
    """The last sticks, scaled by ``params``' ELEV_LIMIT; ``heard``: a ground station has sent sticks."""

    def __init__(self, params: ParamStore):
        self.params = params
        self.command = ActuatorCommand(0.0, 0.0, math.nan)  # elevator rad, throttle %, span (NaN: hold)
        self.heard = False

    def input(self, elevator_frac: float, throttle_frac: float) -> None:
        """Pilot sticks: elevator in [-1, 1] (+ = nose down, as the servo), throttle in [0, 1]."""
        self.heard = True
        lim = self.params.get("ELEV_LIMIT")
        self.command = ActuatorCommand(
            max(-1.0, min(1.0, elevator_frac)) * lim,
            max(0.0, min(1.0, throttle_frac)) * 100.0,
            self.command.xi,
        )

    def manual_command(self, est: EstimatedState, xi_override: float | None) -> ActuatorCommand:
        """MANUAL's command (unsaturated): the sticks; the span from the sticks, else the manual span command
        ``xi_override``, else where it is."""
        m = self.command
        xi = m.xi if math.isfinite(m.xi) else (xi_override if xi_override is not None else est.actuators.xi)
        return ActuatorCommand(m.elevator_rad, m.throttle_pct, xi)
