"""The span as a state of the design, its rate as the morphing input: how the span's limits enter the designs.

A design that treats the span as a static input (``xi = xi_e - k x``) asks for span jumps the actuator cannot
make: in the paper's step ``lqr_span_input`` asks for 1.2 /s against the actuator's 0.25 /s and for a span
beyond its travel, and with a 0.05 /s span the design is the same as with a fast one. Here the span is a
state xi of the design and its rate v = xi' the morphing input:

    z = [x; xi],  z' = [[A, b_xi], [0, 0]] z + [[B, 0], [0, 1]] [u; v],
    cost 1/2 int z' blkdiag(Q, q_xi) z + u' R u + r_v v^2,

b_xi = d f / d xi (exact: the model is affine in xi), q_xi the span's former deviation weight, and the rate's
weight from the rate limit by Bryson's rule, r_v = SPAN_RATE_W / rate^2 (SPAN_RATE_W = 20: in the paper's step
the law's peak rate demand is then 4.8 x the limit, and J within 0.5 % of its best over a 30x range of the
weight, measured in docs/controllers.md). The command integrates v: ``SpanCommand`` clips v to the rate limit
and the span to its travel as it integrates, so the design's span state never winds up past what the wing does
(anti-windup); the commanded span is then a path the actuator follows exactly, and the design's span state is
the wing's as long as the actuator follows (the vehicle's monitor says when it does not, and the design is
re-made for the span as it is: :mod:`autopilot.actuators`).
"""

from __future__ import annotations

import math

import numpy as np

from .base import ActuatorLimits

#: the control step the span command is integrated over: the vehicle runs one command per physics step (10 ms)
CONTROL_STEP_S = 0.01


def rate_weight(limits: ActuatorLimits, w: float) -> float:
    """r_v = w / rate^2: Bryson's rule, a rate at the limit costs as much as w of the span's deviation weight."""
    return w / limits.span_rate_per_s**2


def augment(A: np.ndarray, B: np.ndarray, b_xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A_z, B_z) of z = [x; xi] with inputs [u; v] (module docstring)."""
    n, m = B.shape
    Az = np.zeros((n + 1, n + 1))
    Az[:n, :n] = A
    Az[:n, n] = np.asarray(b_xi, dtype=float).reshape(n)
    Bz = np.zeros((n + 1, m + 1))
    Bz[:n, :m] = B
    Bz[n, m] = 1.0
    return Az, Bz


class SpanCommand:
    """The design's span state xi, moved by the designed rate v each control step within the rate limit and the
    travel (anti-windup: the state stops where the wing must). ``position`` is what is commanded."""

    __slots__ = ("position", "rate_limit", "lo", "hi", "saturated_steps")

    def __init__(self, position: float, limits: ActuatorLimits):
        self.rate_limit, self.lo, self.hi = limits.span_rate_per_s, limits.span_min, limits.span_max
        self.position = min(self.hi, max(self.lo, position))
        self.saturated_steps = 0

    def step(self, v: float) -> float:
        """Move by the rate v (1/s) for one control step; the new commanded span."""
        if not math.isfinite(v):
            return self.position  # hold: the caller counts the non-finite demand
        lim = self.rate_limit
        if abs(v) > lim:
            self.saturated_steps += 1
            v = lim if v > 0 else -lim
        self.position = min(self.hi, max(self.lo, self.position + v * CONTROL_STEP_S))
        return self.position

    def hold(self, position: float) -> None:
        """The span is where it is held (pinned, stuck): the state starts from there when the design frees it."""
        if math.isfinite(position):
            self.position = min(self.hi, max(self.lo, position))
