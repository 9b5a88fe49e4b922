"""An open-loop flight of the plant through its sim link: scripted inputs, no controller.

It exercises the plant exactly as an autopilot would (lockstep over UDP) and
shows the aircraft's own response: trim inputs for the paper's target, an
elevator doublet, a throttle step and a span sweep.
"""

from __future__ import annotations

from dataclasses import dataclass

from morph_core.airframe import Airframe
from morph_core.simlink import ActuatorCommand, SimState
from morph_core.trim import trim_level

from .simclient import SimClient


@dataclass(frozen=True)
class OpenLoopScript:
    """Piecewise inputs around the trim of (airspeed, altitude, xi)."""

    elevator_rad: float
    throttle_pct: float
    xi: float
    doublet_rad: float = 0.02
    throttle_step_pct: float = 10.0
    span_sweep_to: float = 0.6

    def command(self, t_s: float) -> ActuatorCommand:
        de, dt, xi = self.elevator_rad, self.throttle_pct, self.xi
        if 10.0 <= t_s < 11.0:
            de += self.doublet_rad
        elif 11.0 <= t_s < 12.0:
            de -= self.doublet_rad
        if 20.0 <= t_s < 30.0:
            dt += self.throttle_step_pct
        if 35.0 <= t_s < 50.0:
            xi = self.span_sweep_to
        return ActuatorCommand(de, dt, xi)


def script_for_target(airframe: Airframe, airspeed_m_s: float, alt_m: float, xi: float) -> OpenLoopScript:
    t = trim_level(airframe, airspeed_m_s, alt_m, xi)
    return OpenLoopScript(t.elevator_rad, t.throttle_pct, xi)


def fly_open_loop(
    client: SimClient, script: OpenLoopScript, duration_s: float
) -> list[tuple[SimState, ActuatorCommand]]:
    """Lockstep flight: one command per received state, from the plant's initial state."""
    state = client.hello()
    out = []
    while state.time_us < duration_s * 1e6:
        cmd = script.command(state.time_us / 1e6)
        out.append((state, cmd))
        state = client.step(cmd)
    out.append((state, script.command(state.time_us / 1e6)))
    return out
