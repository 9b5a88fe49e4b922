"""Level trim and linearization of the learned model: the equilibrium of the aircraft as flown.

The autopilot's airframe file is a data sheet; a model learned from flights of
the real aircraft knows where it actually trims. The learned model's level trim
at (V, h, xi) solves, for (alpha, delta_e, delta_t) with theta = alpha, q = 0,

    f(x_e, xi) + g(x_e) u_e = 0   on the rows V', alpha', q',

where f is the learned drift at a(xi) (the rows the model learns, and geometry for
theta' = q and h' = V sin(theta - alpha), which hold at a level trim by
construction) and g(x) the model's learned input matrix: the airframe file's (the "known g" of
the paper) with the model's control-effectiveness residual (:meth:`LearnedModel.control_airframe`),
the B_u every learned-model controller uses. Newton's method with the analytic Jacobian of the
network (:meth:`LearnedModel.drift_jacobian`) and a complex-step Jacobian of
g(x) u, started from the airframe's trim when it has one. The same limits as the
airframe trim apply (alpha, elevator, throttle); a model whose equations have no
solution, or one outside them, raises :class:`TrimError` with the reason, and the
vehicle refuses the target.

The linearization there is the learned model's: A = d(f + g u_e)/dx, B = g(x_e),
B_xi = d f / d xi (the learned span effect).

:class:`LearnedTrimCache` offers the same ``get`` and ``airframe`` as
:class:`~autopilot.trim_cache.TrimCache`, so every controller that takes a trim
source takes either; ``with_model`` gives the source for a new model (an
airframe cache returns itself).
"""

from __future__ import annotations

import cmath
import math

import numpy as np

from morph_core.airframe import Airframe
from morph_core.errors import TrimError
from morph_core.longitudinal import control_matrix
from morph_core.trim import (
    ALPHA_LIMIT_RAD,
    ELEVATOR_LIMIT_RAD,
    THROTTLE_MAX_PCT,
    Linearization,
    TrimPoint,
    _check_target,
    trim_level,
)

from .trim_cache import TrimCache

_ROWS = (0, 1, 3)  # V', alpha', q': theta' = q = 0 and h' = 0 hold at a level trim
_COMPLEX_STEP = 1e-30
RESIDUAL_TOL = 1e-9  # m/s^2, rad/s, rad/s^2: far below the model's error, far above rounding
MAX_ITER = 50
_START = (0.05, -0.1, 30.0)  # alpha rad, elevator rad, throttle %: when the airframe has no trim there


def _g(af: Airframe, x) -> np.ndarray:
    return np.array(control_matrix(af, tuple(x)), dtype=float)


def _gu_jacobian(af: Airframe, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """d (g(x) u) / dx (5, 5) by complex step, exact to rounding."""
    J = np.empty((5, 5))
    for j in range(5):
        xc = [complex(v) for v in x]
        xc[j] += 1j * _COMPLEX_STEP
        g = control_matrix(af, xc, lib=cmath)
        J[:, j] = [(row[0] * u[0] + row[1] * u[1]).imag / _COMPLEX_STEP for row in g]
    return J


def _state(V: float, alpha: float, h: float) -> np.ndarray:
    return np.array([V, alpha, alpha, 0.0, h])


def _g_airframe(model, af: Airframe) -> Airframe:
    """The airframe whose g is the model's (the file's g for a model without a residual)."""
    scale = getattr(model, "control_airframe", None)
    return scale(af) if callable(scale) else af


def learned_trim_level(
    model, af: Airframe, airspeed_m_s: float, alt_m: float, xi: float, start: tuple[float, float, float] | None = None
) -> TrimPoint:
    """The learned model's level trim at the target (module docstring); raises TrimError if none, or if the
    trim lies farther from the model's data than its coverage allows (:mod:`.learning.coverage`)."""
    _check_target(airspeed_m_s, alt_m, xi)
    gaf = _g_airframe(model, af)
    if start is None:
        try:
            t = trim_level(af, airspeed_m_s, alt_m, xi)
            start = (t.alpha_rad, t.elevator_rad, t.throttle_pct)
        except TrimError:
            start = _START
    z = np.array(start, dtype=float)
    target = f"V = {airspeed_m_s:g} m/s, h = {alt_m:g} m, xi = {xi:g}"

    def residual(z):
        x = _state(airspeed_m_s, z[0], alt_m)
        return (np.asarray(model.drift(x, xi), dtype=float) + _g(gaf, x) @ z[1:])[list(_ROWS)], x

    r, x = residual(z)
    for _ in range(MAX_ITER):
        if not np.all(np.isfinite(r)) or np.max(np.abs(r)) < RESIDUAL_TOL * 1e-3:
            break
        Jx = np.asarray(model.drift_jacobian(x, xi), dtype=float) + _gu_jacobian(gaf, x, z[1:])
        g = _g(gaf, x)
        J = np.column_stack([Jx[:, 1] + Jx[:, 2], g[:, 0], g[:, 1]])[list(_ROWS)]
        try:
            step = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError:
            break
        # damped: halve the step until the residual falls (the network is far from linear off its data)
        norm0, lam = float(np.max(np.abs(r))), 1.0
        while lam > 1e-3:
            z_new = z + lam * step
            if abs(z_new[0]) <= 1.5:
                r_new, x_new = residual(z_new)
                if np.all(np.isfinite(r_new)) and float(np.max(np.abs(r_new))) < norm0:
                    break
            lam *= 0.5
        else:
            break
        z, r, x = z_new, r_new, x_new
    res = float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else math.inf
    alpha, elevator, throttle = (float(v) for v in z)
    if not res < RESIDUAL_TOL:
        raise TrimError(
            f"the learned model has no level-flight trim for {target}: its equilibrium equations "
            f"have no solution near the airframe's (residual {res:.2g})"
        )
    for bad, what in (
        (abs(alpha) > ALPHA_LIMIT_RAD, f"alpha = {alpha:.3f} rad, beyond +-{ALPHA_LIMIT_RAD} rad"),
        (abs(elevator) > ELEVATOR_LIMIT_RAD, f"elevator = {elevator:.3f} rad, beyond +-{ELEVATOR_LIMIT_RAD} rad"),
        (not 0.0 <= throttle <= THROTTLE_MAX_PCT, f"throttle = {throttle:.1f} %, outside 0..{THROTTLE_MAX_PCT:g} %"),
    ):
        if bad:
            raise TrimError(f"the learned model has no level-flight trim for {target}: it needs {what}")
    coverage = getattr(model, "coverage", None)
    outside = coverage.outside(airspeed_m_s, alt_m, alpha, xi) if coverage is not None else ""
    if outside:
        raise TrimError(f"target {target} refused: its learned trim at {outside}")
    return TrimPoint(airspeed_m_s, alt_m, xi, alpha, alpha, elevator, throttle, res)


def learned_linearize(model, af: Airframe, airspeed_m_s: float, alt_m: float, xi: float) -> Linearization:
    """The learned trim and the learned model's Jacobians there (module docstring)."""
    tp = learned_trim_level(model, af, airspeed_m_s, alt_m, xi)
    x, u = np.array(tp.state), np.array(tp.inputs)
    gaf = _g_airframe(model, af)
    A = np.asarray(model.drift_jacobian(x, xi), dtype=float) + _gu_jacobian(gaf, x, u)
    B = _g(gaf, x)
    B_xi = np.asarray(model.drift_span_derivative(x, xi), dtype=float).reshape(5, 1)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B_xi))):
        raise TrimError(
            f"the learned model's Jacobians are not finite at its trim for V = {airspeed_m_s:g} m/s, "
            f"h = {alt_m:g} m, xi = {xi:g}"
        )
    return Linearization(tp, A, B, B_xi)


class LearnedTrimCache(TrimCache):
    """Learned-model linearizations, cached and keyed as :class:`TrimCache` keys them (1 cm/s, 1 cm, 1e-6 in xi)."""

    kind = "learned"

    def __init__(self, model, airframe: Airframe, size: int = 256):
        if model is None:
            raise TrimError("trims from the learned model need a model bundle")
        for name in ("drift", "drift_jacobian", "drift_span_derivative"):
            if not callable(getattr(model, name, None)):
                raise TrimError(f"this learned model has no {name}(): its own trim cannot be solved")
        self.model = model
        super().__init__(airframe, size)

    def _solve(self, key: tuple[int, int, int]) -> Linearization:
        v_cm, h_cm, xi_u = key
        return learned_linearize(self.model, self.airframe, v_cm / 100.0, h_cm / 100.0, xi_u / 1e6)

    def with_model(self, model) -> LearnedTrimCache:
        return LearnedTrimCache(model, self.airframe)


def trim_or_file(trims, airspeed_m_s: float, alt_m: float, xi: float):
    """(linearization, from_file): the learned model's own trim and linearization at a target, or, where the
    model has none (outside the flights it was taught on: at 8700 m the shipped model needs alpha = 1.02 rad to
    hold level flight), the airframe file's (``from_file`` True). A learned-model controller then flies its design
    about the file's trim (the model's drift bent to hold it, as with TRIM_SRC 0) instead of refusing the target;
    any other trim source raises as before. Model acceptance does not use this: a candidate model is still
    judged by its own trims."""
    try:
        return trims.get(airspeed_m_s, alt_m, xi), False
    except TrimError:
        if getattr(trims, "kind", "") != "learned":
            raise
    file_trims = getattr(trims, "_file_trims", None)
    if file_trims is None:
        file_trims = trims._file_trims = TrimCache(trims.airframe)
    return file_trims.get(airspeed_m_s, alt_m, xi), True
