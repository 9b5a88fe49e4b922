"""Level-flight trim and Jacobian linearization of the longitudinal model.

Trim solves f_n(x_e, xi_e) + g_n(x_e) u_e = 0 with gamma = 0 (theta = alpha)
and q = 0 for (alpha, delta_e, delta_t) by Newton's method. Jacobians come from
complex-step differentiation of :func:`longitudinal.derivatives`, exact to
rounding, so the residual and the Jacobians need no finite-difference step.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from .airframe import Airframe
from .errors import TrimError
from .longitudinal import INPUT_NAMES, N_INPUT, N_STATE, STATE_NAMES, derivatives

ELEVATOR_LIMIT_RAD = 0.7
THROTTLE_MAX_PCT = 100.0
# Beyond this the paper's linear-in-alpha lift fit ("normal attack angle") is meaningless.
ALPHA_LIMIT_RAD = 0.35
_COMPLEX_STEP = 1e-30


@dataclass(frozen=True)
class TrimPoint:
    """A level-flight equilibrium (x_e, u_e, xi_e) in SI units, throttle in %."""

    airspeed_m_s: float
    alt_m: float
    xi: float
    alpha_rad: float
    theta_rad: float
    elevator_rad: float
    throttle_pct: float
    residual: float

    @property
    def state(self) -> tuple[float, ...]:
        return (self.airspeed_m_s, self.alpha_rad, self.theta_rad, 0.0, self.alt_m)

    @property
    def inputs(self) -> tuple[float, float]:
        return (self.elevator_rad, self.throttle_pct)

    def as_dict(self) -> dict[str, float]:
        return {
            "alpha_rad": self.alpha_rad,
            "theta_rad": self.theta_rad,
            "elevator_rad": self.elevator_rad,
            "throttle_pct": self.throttle_pct,
            "residual": self.residual,
        }


def _check_target(airspeed_m_s: float, alt_m: float, xi: float) -> None:
    for name, v in (("airspeed", airspeed_m_s), ("altitude", alt_m), ("xi", xi)):
        if not math.isfinite(v):
            raise TrimError(f"{name} must be finite, got {v}")
    if airspeed_m_s <= 0.0:
        raise TrimError(f"airspeed must be positive, got {airspeed_m_s} m/s")
    if not 0.0 <= alt_m < 11000.0:
        raise TrimError(f"altitude {alt_m} m is outside the troposphere fit (0 to 11000 m)")
    if not 0.0 <= xi <= 1.0:
        raise TrimError(f"the span ratio xi must be in [0, 1], got {xi}")


def _level_residual(af: Airframe, z, airspeed_m_s, alt_m, xi, lib):
    alpha, elevator, throttle = z
    d = derivatives(af, (airspeed_m_s, alpha, alpha, 0.0, alt_m), elevator, throttle, xi, lib)
    return (d[0], d[1], d[3])  # V', alpha', q'; theta' = q = 0 and h' = 0 hold by construction


def trim_level(
    af: Airframe, airspeed_m_s: float, alt_m: float, xi: float, *, tol: float = 1e-12, max_iter: int = 50
) -> TrimPoint:
    """Level-flight trim at the given airspeed, altitude and span; raises TrimError if none."""
    _check_target(airspeed_m_s, alt_m, xi)
    z = np.array([0.05, -0.1, 30.0])
    for _ in range(max_iter):
        r = np.array(_level_residual(af, z, airspeed_m_s, alt_m, xi, math))
        if not np.all(np.isfinite(r)):
            break
        if np.max(np.abs(r)) < tol:
            break
        J = np.empty((3, 3))
        for j in range(3):
            zc = z.astype(complex)
            zc[j] += 1j * _COMPLEX_STEP
            J[:, j] = np.imag(_level_residual(af, zc, airspeed_m_s, alt_m, xi, cmath)) / _COMPLEX_STEP
        try:
            step = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError:
            break
        z = z + step
        if not np.all(np.isfinite(z)) or abs(z[0]) > 1.5:
            break
    alpha, elevator, throttle = (float(v) for v in z)
    r = np.array(_level_residual(af, z, airspeed_m_s, alt_m, xi, math))
    residual = float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else math.inf
    target = f"V = {airspeed_m_s:g} m/s, h = {alt_m:g} m, xi = {xi:g}"
    if not residual < 1e-8:
        raise TrimError(f"no level-flight trim for {target}: the equilibrium equations have no solution")
    if abs(alpha) > ALPHA_LIMIT_RAD:
        raise TrimError(
            f"no level-flight trim for {target}: needs alpha = {alpha:.3f} rad, "
            f"beyond the model's +-{ALPHA_LIMIT_RAD} rad"
        )
    if abs(elevator) > ELEVATOR_LIMIT_RAD:
        raise TrimError(
            f"no level-flight trim for {target}: needs elevator = {elevator:.3f} rad, beyond +-{ELEVATOR_LIMIT_RAD} rad"
        )
    if not 0.0 <= throttle <= THROTTLE_MAX_PCT:
        raise TrimError(
            f"no level-flight trim for {target}: needs throttle = {throttle:.1f} %, outside 0..{THROTTLE_MAX_PCT:g} %"
        )
    return TrimPoint(airspeed_m_s, alt_m, xi, alpha, alpha, elevator, throttle, residual)


@dataclass(frozen=True)
class Linearization:
    """x' = A dx + B du + B_xi dxi about a trim; rows/columns in the index-map order."""

    trim: TrimPoint
    A: np.ndarray  # (N_STATE, N_STATE)
    B: np.ndarray  # (N_STATE, N_INPUT), throttle column per %
    B_xi: np.ndarray  # (N_STATE, 1)

    def as_dict(self) -> dict:
        return {
            "state": list(STATE_NAMES),
            "inputs": list(INPUT_NAMES),
            "trim": self.trim.as_dict(),
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "B_xi": self.B_xi.tolist(),
        }


def jacobians(af: Airframe, x, u, xi):
    """Complex-step Jacobians (A, B, B_xi) of x_n' at (x, u, xi)."""
    base = [complex(v) for v in (*x, *u, xi)]
    cols = []
    for j in range(len(base)):
        p = list(base)
        p[j] += 1j * _COMPLEX_STEP
        d = derivatives(af, p[:N_STATE], p[N_STATE], p[N_STATE + 1], p[-1], cmath)
        cols.append([v.imag / _COMPLEX_STEP for v in d])
    J = np.array(cols).T
    return J[:, :N_STATE], J[:, N_STATE : N_STATE + N_INPUT], J[:, -1:]


def linearize(af: Airframe, airspeed_m_s: float, alt_m: float, xi: float) -> Linearization:
    """Trim at the target, then the Jacobians there."""
    tp = trim_level(af, airspeed_m_s, alt_m, xi)
    A, B, B_xi = jacobians(af, tp.state, tp.inputs, xi)
    return Linearization(tp, A, B, B_xi)
