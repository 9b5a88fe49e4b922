"""The actuators' mean offset from their commands, estimated from the measured positions and taken out of the
command.

Actuator noise that reaches the end of an actuator's travel is clipped there, so its mean is no longer zero:
throttle noise with a standard deviation of 55 % of travel about a 42 % command averages 45 % (clipped more at
0 than at 100), span noise of 0.55 about a 0.2 command averages 0.32. No controller designed for the command it
sends then holds its target: the aircraft flies a trim it was not given (the paper's noise read literally,
``noise-30pct-variance``, ended 0.6-1.8 m/s off with every controller). The vehicle sees where the actuators
are (the plant's measured positions, the actuator monitor's input), so it can measure the offset as the mean of
measured minus expected, per channel,

    b' = (y - m - b) / ACT_BIAS_TAU,

where y is the measured position and m where the actuator monitor's model of the actuator puts it for the
commands sent (the command itself for elevator and throttle, the span's rate limit and lag applied for the
span), and send c - b for a demand c. It is an estimate of the offset at the command flown, not an integrator:
at a limit the clipped command does not wind it up, and the loop b -> c - b -> b converges because the clipped
mean moves less than its command (slope between 0 and 1). An actuator that follows its command exactly gives
b = 0 and the command goes out unchanged. A channel the monitor finds stuck, slow or pinned is a fault, not an
offset: its estimate is cleared and held at 0 while the finding stands.

The time constant trades the estimate's own noise (a white noise of standard deviation s at a 100 Hz step leaves
s sqrt(0.005 / TAU) in b: 1.7 % of throttle at 5 s with s = 55 %) against how fast an offset is removed (three
time constants). Only simulated time enters: a lockstep flight repeats exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence

from morph_core.simlink import ActuatorCommand, actuator_command

CHANNELS = ("elevator", "throttle", "span")
isfinite = math.isfinite
#: the estimate restarts after a gap in the simulated time longer than this (a plant restart, a disarmed spell)
RESTART_GAP_S = 1.0


class ActuatorBias:
    """The estimate of the module docstring; ``param`` reads ACT_BIAS_TAU (s, 0: off) at every step."""

    def __init__(self, param: Callable[[str], float]):
        self.param = param
        self.reset()

    def reset(self) -> None:
        self.bias = {name: 0.0 for name in CHANNELS}
        self._t: float | None = None

    def observe(
        self,
        t_s: float,
        expected: Sequence[float | None],
        measured: ActuatorCommand,
        faulty: Collection[str] = (),
    ) -> None:
        """One step at simulated time ``t_s``: where the actuators should be for the commands sent
        (``expected``, elevator, throttle, span; None before the monitor's model has one) against where they
        were (``measured``); ``faulty`` names the channels with a finding standing (their estimate is cleared)."""
        tau = self.param("ACT_BIAS_TAU")
        if tau <= 0 or not math.isfinite(t_s):
            self.reset()
            return
        if self._t is not None and not 0.0 < t_s - self._t <= RESTART_GAP_S:
            self.reset()
        dt = 0.0 if self._t is None else t_s - self._t
        self._t = t_s
        a = dt / (tau + dt)
        bias = self.bias
        m_e, m_t, m_s = expected
        # channel by channel, written out (once per step); a hostile reading (not finite) is skipped
        if faulty and "elevator" in faulty:
            bias["elevator"] = 0.0
        elif m_e is not None and isfinite(y := measured.elevator_rad) and isfinite(m_e):
            bias["elevator"] += a * (y - m_e - bias["elevator"])
        if faulty and "throttle" in faulty:
            bias["throttle"] = 0.0
        elif m_t is not None and isfinite(y := measured.throttle_pct) and isfinite(m_t):
            bias["throttle"] += a * (y - m_t - bias["throttle"])
        if faulty and "span" in faulty:
            bias["span"] = 0.0
        elif m_s is not None and isfinite(y := measured.xi) and isfinite(m_s):
            bias["span"] += a * (y - m_s - bias["span"])

    def remove(self, cmd: ActuatorCommand) -> ActuatorCommand:
        """``cmd`` less the estimated offsets (``cmd`` itself while they are all 0)."""
        b = self.bias
        if b["elevator"] == 0.0 and b["throttle"] == 0.0 and b["span"] == 0.0:
            return cmd
        return actuator_command(cmd.elevator_rad - b["elevator"], cmd.throttle_pct - b["throttle"], cmd.xi - b["span"])
