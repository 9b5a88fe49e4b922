"""LQR about the trim of the active target: at a fixed span (the paper's baseline), with the span
as a third input on the airframe file, and the same on the learned model's trim and Jacobians."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

from morph_core import kernels
from morph_core.errors import ConfigurationError
from morph_core.simlink import ActuatorCommand, actuator_command
from morph_core.trim import TrimPoint

from ..trim_cache import TrimSource
from .base import ActuatorLimits, ControllerBase, FlightTarget
from .span_state import SpanCommand, augment, rate_weight

# The paper's fixed-span comparison (Section V).
PAPER_Q = (200.0, 8000.0, 8000.0, 30000.0, 200.0)
PAPER_R = (3000.0, 0.5)
PAPER_XI = 0.2


@dataclass(frozen=True)
class LqrWeights:
    q: tuple[float, float, float, float, float] = PAPER_Q
    r: tuple[float, float] = PAPER_R

    def __post_init__(self) -> None:
        if len(self.q) != 5 or len(self.r) != 2:
            raise ConfigurationError("LQR needs 5 state weights and 2 input weights")
        if min(self.q) < 0 or min(self.r) <= 0:
            raise ConfigurationError("LQR weights: Q >= 0 and R > 0 on the diagonal")


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """K = R^-1 B^T P with P the stabilizing solution of the CARE."""
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


class AffineLaw:
    """u = u_0 - K (x - x_e) on the compiled kernel (:func:`morph_core.kernels.command.affine`):
    what a linear controller's command costs per step without numpy's per-call overhead."""

    def __init__(self, x_e, u_0, K):
        from morph_core.kernels.command import affine, affine_buffer

        self._fn, self._cb = affine, affine_buffer(x_e, u_0, K)
        preload = (affine, (self._cb, np.asarray(x_e, dtype=float)))
        self._loading: kernels.Preload | None = kernels.Preload(preload)  # not in a flight step

    @staticmethod
    def wanted() -> bool:
        """Whether a controller built now takes the compiled command (the MORPH_COMPILED switch)."""
        return kernels.enabled()

    def __call__(self, x) -> tuple[float, float, float]:
        if self._loading is not None:
            self._loading.wait()
            self._loading = None
        x = np.asarray(x, dtype=float)
        if x.shape != (5,):
            raise ValueError(f"state must be 5 numbers [V, alpha, theta, q, h], got shape {x.shape}")
        return self._fn(self._cb, x)


class LqrFixedSpan(ControllerBase):
    """u = u_e - K (x - x_e) with K from the Jacobians at the target's trim, span held."""

    name = "lqr_fixed_span"

    def __init__(self, trims: TrimSource, weights: LqrWeights = LqrWeights(), xi: float = PAPER_XI):
        self.trims = trims
        self.weights = weights
        self.xi = xi  # the span ratio ξ it holds when the target pins none
        self.Q = np.diag(weights.q)
        self.R = np.diag(weights.r)
        self._gains: dict[tuple, np.ndarray] = {}
        self.trim: TrimPoint | None = None
        self.retrims = 0
        self._compiled = AffineLaw.wanted()
        self._law: AffineLaw | None = None

    def set_target(self, target: FlightTarget) -> TrimPoint:
        xi = self.xi if target.xi is None else target.xi
        lin = self.trims.get(target.airspeed_m_s, target.alt_m, xi)
        key = (lin.trim.airspeed_m_s, lin.trim.alt_m, xi)
        if key not in self._gains:
            self._gains[key] = lqr_gain(lin.A, lin.B, self.Q, self.R)
        self.K = self._gains[key]
        self.trim = lin.trim
        self.x_e = np.array(lin.trim.state)
        self.u_e = np.array(lin.trim.inputs)
        self._law = AffineLaw(self.x_e, self.u_e, self.K) if self._compiled else None
        self.retrims += 1
        return lin.trim

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        assert self.trim is not None  # set_target runs before the first command
        if self._law is not None:
            u0, u1, _ = self._law(x)
            return actuator_command(u0, u1, self.trim.xi)
        du = self.K @ (np.asarray(x, dtype=float) - self.x_e)
        return ActuatorCommand(float(self.u_e[0] - du[0]), float(self.u_e[1] - du[1]), self.trim.xi)

    def stats(self) -> dict:
        return {"controller": self.name, "retrims": self.retrims, "fallbacks": 0}


class LqrSpanInput(ControllerBase):
    """LQR on the airframe's linearization with the span as a state and its rate as the third input
    (:mod:`.span_state`): what a control engineer would try first, with the actuator's travel and rate in the
    design. [u; v] = -K_z (z - z_e), z = [x; xi]; the span command integrates v within the rate limit and the
    travel. The span's deviation weight ``r_span`` (LQRS_R_SPAN) is the state weight on xi, the rate's weight
    ``SPAN_RATE_W / rate^2``.

    Limits of elevator and throttle: when the law's demand for one of them is beyond its travel, the other
    inputs fly the gains designed without it (``reduced``, solved once per target) while it sits on its limit.
    A target that pins the span (``target.xi``: a manual span command, or a span the vehicle found stuck) is
    flown by the fixed-span LQR of elevator and throttle at that span: the design for the input as it is."""

    name = "lqr_span_input"

    def __init__(
        self,
        trims: TrimSource,
        q: Sequence[float],
        r: Sequence[float],
        r_span: float,
        xi_e: float,
        limits: ActuatorLimits = ActuatorLimits(),
        rate_w: float = 20.0,
        xi_now: float | None = None,
    ):
        if len(q) != 5 or len(r) != 2 or min(q) < 0 or min(r) <= 0 or not r_span > 0 or not rate_w > 0:
            raise ConfigurationError(
                "LQR with span input: 5 weights Q >= 0, 2 weights R > 0, R_span > 0 and a rate weight > 0"
            )
        self.trims, self.xi_e, self.limits = trims, xi_e, limits
        self.Q = np.diag(q)
        self.R = np.diag(r)
        self.Qz = np.diag([*q, r_span])
        self.Rz = np.diag([*r, rate_weight(limits, rate_w)])
        self.span = SpanCommand(xi_e if xi_now is None else xi_now, limits)
        self.pinned: float | None = None
        self.trim: TrimPoint | None = None
        self.retrims = 0
        self.reduced_steps = {"elevator": 0, "throttle": 0}
        self._compiled = AffineLaw.wanted()
        self._law: AffineLaw | None = None
        self._u0_terms = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # (u_e, 0) and K's span column, set by set_target

    def _linearization(self, target: FlightTarget):
        """The target's linearization (a learned source without a trim there: the airframe file's, counted)."""
        from ..learned_trim import trim_or_file

        lin, from_file = trim_or_file(
            self.trims, target.airspeed_m_s, target.alt_m, self.xi_e if target.xi is None else target.xi
        )
        self.file_trim_targets = getattr(self, "file_trim_targets", 0) + int(from_file)
        return lin

    def set_target(self, target: FlightTarget) -> TrimPoint:
        lin = self._linearization(target)
        self.pinned = target.xi
        self.trim = lin.trim
        self.x_e = np.array(lin.trim.state)
        self.u_e = np.array(lin.trim.inputs)
        if self.pinned is not None:  # the span as it is: elevator and throttle alone
            self.span.hold(self.pinned)
            self.K = lqr_gain(lin.A, lin.B, self.Q, self.R)
            self.reduced = {}
        else:
            Az, Bz = augment(lin.A, lin.B, lin.B_xi)
            self.K = lqr_gain(Az, Bz, self.Qz, self.Rz)
            # without elevator (column 0) or throttle (1): the gains of the other two, that input on its limit
            self.reduced = {
                i: lqr_gain(Az, np.delete(Bz, i, axis=1), self.Qz, np.delete(np.delete(self.Rz, i, 0), i, 1))
                for i in (0, 1)
            }
        self._law = AffineLaw(self.x_e, self._u0(), self.K[:, :5]) if self._compiled else None
        if self.pinned is None:  # _u0's numbers as floats: the compiled step writes them without numpy calls
            k = self.K[:, 5]
            self._u0_terms = (float(self.u_e[0]), float(self.u_e[1]), 0.0), (float(k[0]), float(k[1]), float(k[2]))
        self.retrims += 1
        return lin.trim

    def _u0(self) -> np.ndarray:
        """The law's constant part this step: u_e, and the span state's share of the feedback."""
        if self.pinned is not None:
            return self.u_e
        assert self.trim is not None  # set_target runs before the first command
        return np.append(self.u_e, 0.0) - self.K[:, 5] * (self.span.position - self.trim.xi)

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        if self.pinned is not None:
            if self._law is not None:
                e, t, _ = self._law(x)
            else:
                e, t = self.u_e - self.K @ (np.asarray(x, dtype=float) - self.x_e)
            return actuator_command(float(e), float(t), self.pinned)
        if self._law is not None:
            # the span state moved: the law's constant part with it (_u0, the same operations on floats)
            (a0, a1, a2), (k0, k1, k2) = self._u0_terms
            assert self.trim is not None  # set_target runs before the first command
            d = self.span.position - self.trim.xi
            cb = self._law._cb
            cb[6], cb[7], cb[8] = a0 - k0 * d, a1 - k1 * d, a2 - k2 * d
            e, t, v = self._law(x)
        else:
            e, t, v = self._u0() - self.K[:, :5] @ (np.asarray(x, dtype=float) - self.x_e)
        # an input beyond its limit (elevator first, then throttle) holds it there, the others re-designed
        lim = self.limits
        hi = lim.elevator_rad
        if not -hi <= e <= hi and math.isfinite(e):
            e, t, v = self._reduced(0, min(hi, max(-hi, e)), x)
        else:
            lo, hi = lim.throttle_min_pct, lim.throttle_max_pct
            if not lo <= t <= hi and math.isfinite(t):
                e, t, v = self._reduced(1, min(hi, max(lo, t)), x)
        return actuator_command(float(e), float(t), self.span.step(float(v)))

    def _reduced(self, i: int, held: float, x) -> tuple[float, float, float]:
        """Input ``i`` on its limit ``held``; the other two from the gains designed without it."""
        self.reduced_steps[("elevator", "throttle")[i]] += 1
        assert self.trim is not None  # set_target runs before the first command
        z = np.append(np.asarray(x, dtype=float) - self.x_e, self.span.position - self.trim.xi)
        other = -self.reduced[i] @ z
        free = 1 - i
        out = [0.0, 0.0, float(other[1])]
        out[i] = held
        out[free] = float(self.u_e[free] + other[0])
        return out[0], out[1], out[2]

    def stats(self) -> dict:
        return {
            "controller": self.name,
            "retrims": self.retrims,
            "fallbacks": 0,
            "span_rate_limited_steps": self.span.saturated_steps,
            "reduced_design_steps": dict(self.reduced_steps),
            "file_trim_targets": getattr(self, "file_trim_targets", 0),
        }


class LqrLearned(LqrSpanInput):
    """LQR with the span input on the learned model: its own level trim and its Jacobians there
    (A = d(f + g u_e)/dx, B = g, B_xi = the learned d f/d xi; :mod:`autopilot.learned_trim`).
    The same weights as ``lqr_span_input``: beside it, it tells the model's effect from the
    game's (beside ``csdre_manifold``)."""

    name = "lqr_learned"
    uses_model = True

    def __init__(
        self,
        trims: TrimSource,
        q: Sequence[float],
        r: Sequence[float],
        r_span: float,
        xi_e: float,
        limits: ActuatorLimits = ActuatorLimits(),
        rate_w: float = 20.0,
        xi_now: float | None = None,
    ):
        if trims.kind != "learned":
            raise ConfigurationError("lqr_learned flies the learned model's trim: give it a learned trim source")
        super().__init__(trims, q, r, r_span, xi_e, limits, rate_w, xi_now)
        self.model_swaps = 0
        self.target: FlightTarget | None = None

    def set_target(self, target: FlightTarget) -> TrimPoint:
        trim = super().set_target(target)
        self.target = target
        return trim

    def set_model(self, model) -> None:
        """A new learned model between two steps: its trim and gains, or TrimError and the old one flies."""
        trims = self.trims.with_model(model)
        if self.target is not None:
            xi = self.xi_e if self.target.xi is None else self.target.xi
            trims.get(self.target.airspeed_m_s, self.target.alt_m, xi)  # raises before anything changes
        self.trims = trims
        self.model_swaps += 1
        if self.target is not None:
            self.set_target(self.target)

    def stats(self) -> dict:
        return {**super().stats(), "model_swaps": self.model_swaps}
