"""The coordinated controller: a Nash game between flight control and wing morphing.

Per control step (DESIGN section 6, paper Algorithm 3):

1. x = x_n - x_e about the target's trim (x_e, u_e at xi_e): the learned model's own
   (``trims`` a :class:`~autopilot.learned_trim.LearnedTrimCache`, parameter TRIM_SRC 1) or
   the airframe file's, the learned model's a then bent to hold it (:mod:`.sdc`);
2. A(x), B_u = g(x_n), B_a = Phi(x_n) ("paper") or Phi(x_n) D ("manifold")
   from the learned model (:mod:`.sdc`);
3. the stabilizing Nash pair (P_u, P_a) of the coupled SDREs by Lyapunov
   iterations warm-started from the last step, within a time budget (:mod:`.nash`);
4. u = u_e - K_u x, delta = -K_a x, the span from delta (in paper mode the continuous
   projection of Phi(x_n)(a_e + delta) onto the model's span line, or the paper's
   classifier with ``span_estimator="classifier"``; the manifold coordinate otherwise).

Pipelined (the default): the command for x_k uses the gains solved at x_(k-1),
and the solve at x_k runs after the command has gone out (:meth:`refresh`),
while the plant integrates the next step. The state in the feedback is always
the fresh one; only the gains are one 10 ms sample old. In the paper's
scenario J is the same to 0.1 % either way, and the solve leaves the path from
state in to command out.

Manifold mode uses one direction (rank 1) by default: then every morphing
output is a span the wing can take. With the three directions that hold 99.9 %
of the a_k's variance, two of them are drifts no span produces (the line from
coordinate to span ignores them) and the game leans on authority it does not
have: in the paper's scenario J rose from 2601 (rank 1) to 4626 (rank 2).

A pair that did not converge, does not stabilize or is not finite is never
applied: the last good gains are, and without any, LQR at the trim of the
airframe model (span held at xi_e). Each fallback is counted.

The span's limits in the game (``span_state``, GAME_SPAN_STATE 1, the default): the span is a state of the
game and the morphing player's input is its rate v (:mod:`.span_state`), so its travel and rate limits are
the design's: z = [x; xi], A_z(z) = [[A(x), b_xi(x)], [0, 0]] with b_xi(x) = d f / d xi at x_n (exact: the
learned f is affine in a, a affine in xi along the span line), B_u,z = [g; 0], B_a,z = [0; 1], Q_z =
blkdiag(Q, r_span), R_a = SPAN_RATE_W / rate^2; the span command integrates v within the rate limit and the
travel. In manifold mode b_xi = Phi(x_n) D / (d xi / d c); in paper mode (``csdre_paper``) the morphing player's
input is limited the same way to what the wing can do, b_xi = Phi(x_n) d a / d xi: the paper's free a in R^25
asks for drifts no span produces (DESIGN 8.7), so the design for the input as it is is the game over the span.
GAME_SPAN_STATE 0 flies the static span of the paper (delta = -K_a x, the span from delta), for comparison.

A target that pins the span (``target.span``: a manual span command or a span the vehicle found stuck) is
flown by the flight player alone: the morphing player has no input left, and the flight player's SDRE at that
span is the design for the input as it is.

A morphing player with an objective of its own (``own_throttle`` > 0, GAME_OWN_THR): its cost also charges the
flight player's throttle, J_a = 1/2 int z'Q z + R_a v^2 + w_T (delta_t - delta_t,e)^2 (:mod:`.nash`'s ``Rau``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from morph_core.errors import ConfigurationError, ModelUnusableError, MorphError
from morph_core.kernels import Preload
from morph_core.simlink import ActuatorCommand, actuator_command
from morph_core.trim import TrimPoint

from ..trim_cache import TrimSource
from .base import ActuatorLimits, ControllerBase, FlightTarget
from .lqr import lqr_gain
from .nash import GameProblem, OnlineNash, solve_nash, solve_nash_compiled
from .sdc import SdcModel
from .span_state import SpanCommand, augment, rate_weight

log = logging.getLogger("autopilot.csdre")

# The game's weights (paper Section V): Q_u = Q_a, R_u.
GAME_Q = (20.0, 2000.0, 700.0, 200.0, 2.0)
GAME_R = (1500.0, 0.25)
GAME_XI_E = 0.2


@dataclass(frozen=True)
class GameWeights:
    q: tuple[float, ...] = GAME_Q  # Q_u = Q_a, on [V, alpha, theta, q, h]
    r: tuple[float, float] = GAME_R  # R_u on [elevator rad, throttle %]
    r_a: float = 100.0  # R_a = r_a * I (n_a, paper mode); per span ratio^2 (manifold mode)
    r_span: float = 125.0  # the span state's weight per span ratio^2 (span_state designs)

    def __post_init__(self) -> None:
        if len(self.q) != 5 or len(self.r) != 2:
            raise ConfigurationError("the game needs 5 state weights and 2 input weights")
        if min(self.q) < 0 or min(self.r) <= 0 or not self.r_a > 0 or not self.r_span > 0:
            raise ConfigurationError("game weights: Q >= 0, R_u > 0, R_a > 0 and the span's weight > 0")


class CsdreController(ControllerBase):
    """``csdre_paper`` or ``csdre_manifold`` behind the one controller interface."""

    uses_model = True

    def __init__(
        self,
        trims: TrimSource,
        model,
        mode: str = "manifold",
        weights: GameWeights = GameWeights(),
        xi_e: float = GAME_XI_E,
        eps: float = 1e-5,
        budget_s: float = 0.002,
        nodes: int = 4,
        manifold_rank: int = 1,
        pipelined: bool = True,
        newton: bool = False,
        max_iter: int = 20,
        span_estimator: str = "projection",
        span_state: bool = True,
        limits: ActuatorLimits = ActuatorLimits(),
        rate_w: float = 20.0,
        span_now: float | None = None,
        own_throttle: float = 0.0,
    ):
        if model is None:
            raise ModelUnusableError("the coordinated controller needs a learned model (bundle)")
        if not (own_throttle >= 0 and math.isfinite(own_throttle)) or not rate_w > 0:
            raise ConfigurationError("the morphing player's own throttle weight must be >= 0 and the rate weight > 0")
        self.span_state = span_state and (mode == "paper" or manifold_rank == 1)
        self.limits = limits
        self.r_v = rate_weight(limits, rate_w)
        self.own_throttle = float(own_throttle)
        self.span = SpanCommand(xi_e if span_now is None else span_now, limits)
        self.pinned: float | None = None
        self.name = f"csdre_{mode}"
        self.mode = mode
        self.trims = trims
        self.weights = weights
        self.xi_e_default = xi_e
        self.eps, self.budget_s, self.nodes, self.manifold_rank = eps, budget_s, nodes, manifold_rank
        self.span_estimator = span_estimator
        self.pipelined = pipelined
        self.max_iter = max_iter
        # Lockstep (the default, and every in-process run): the solve is bounded by iterations only,
        # so a flight repeats exactly on an idle or a loaded machine. Real time adds the wall-clock budget.
        self.realtime = False
        self._held: tuple[np.ndarray, np.ndarray | None] | None = None  # gains solved at the last state
        self._pending: np.ndarray | None = None  # the state to solve at next
        self.Q = np.diag(weights.q)
        self.R = np.diag(weights.r)
        # Online, Newton's extra 30-unknown solve and checks cost more than the sweeps it saves
        # (warm starts converge in ~3 sweeps), and nothing reads the residuals.
        self.solver = OnlineNash(
            newton=newton, residuals=False, solver=solve_nash if (self.span_state and self.own_throttle > 0) else None
        )
        self.trim: TrimPoint | None = None
        self.target: FlightTarget | None = None
        self.fallbacks = {"last_good": 0, "lqr": 0, "non_finite_command": 0}
        self.last_error = ""
        self.retrims = 0
        self.model_swaps = 0
        self._last_good: tuple[np.ndarray, np.ndarray] | None = None
        self.set_model(model, retarget=False)

    def set_lockstep(self, lockstep: bool) -> None:
        """The plant runs in lockstep (iteration budget only) or real time (also ``budget_s``)."""
        self.realtime = not lockstep

    # --- model and target -----------------------------------------------------
    def set_model(self, model, retarget: bool = True) -> None:
        """A new learned model (between two steps): new SDC model, the solver starts afresh.

        With trims from the learned model the target's trim is the new model's: a model without
        one there raises TrimError before anything changes, and the old model keeps flying."""
        rank = self.manifold_rank if self.mode == "manifold" else None
        trims = self.trims.with_model(model)
        sdc = SdcModel(
            model, trims.airframe, mode=self.mode, nodes=self.nodes, rank=rank, span_estimator=self.span_estimator
        )
        if retarget and self.target is not None:
            xi_e = self.xi_e_default if self.target.span is None else self.target.span
            trims.get(self.target.airspeed_m_s, self.target.alt_m, xi_e)  # raises if the new model has no trim here
        self.trims, self.sdc = trims, sdc
        self.Ra = np.full(self.sdc.m_a, self.weights.r_a)
        if self.mode == "manifold":
            # r_a is per unit of span ratio squared: the coordinate's weight is r_a (d xi / d c)^2, so a
            # retrained model (another scale of c) keeps the same morphing effort per unit of span
            slope = self.sdc.manifold.line_coef[:-1]
            self.Ra = self.weights.r_a * slope**2
        self._template: GameProblem | None = None
        self._template_pinned: GameProblem | None = None
        self._a1 = None
        if self.span_state and self.mode == "paper":  # d a / d xi of the model's span line, about xi_e
            lo, hi = float(model.xi.min()), float(model.xi.max())
            self._a1 = (model.a_at(hi) - model.a_at(lo)) / (hi - lo)
        # compiled kernels (MORPH_COMPILED): the whole gains() in one call, and the command (the static span's
        # 5-state game only; the span-state game takes the SDC kernel and the n-generic Nash kernel)
        self._compiled = None
        if sdc.kernel is not None and not self.span_state:
            from .compiled_game import CompiledGame

            self._compiled = CompiledGame(sdc, self.Q, self.R, self.Ra)
        # (kernel, its buffer) of the compiled command at the current trim
        self._law: tuple[Callable[..., tuple[float, float, float]], np.ndarray] | None = None
        self.solver.last = None
        self._last_good = None
        self._held = self._pending = None
        self.model_swaps += int(retarget)
        if retarget and self.target is not None:
            self.set_target(self.target)

    def _target_trim(self, trims, target: FlightTarget):
        """The target's trim: the learned model's own, or where it has none the airframe file's
        (:func:`~autopilot.learned_trim.trim_or_file`, counted in ``file_trim_targets``)."""
        from ..learned_trim import trim_or_file

        xi_e = self.xi_e_default if target.span is None else target.span
        lin, from_file = trim_or_file(trims, target.airspeed_m_s, target.alt_m, xi_e)
        if from_file:
            self.file_trim_targets = getattr(self, "file_trim_targets", 0) + 1
            log.warning(
                "%s: the learned model has no trim at %.1f m/s, %.0f m: flying about the airframe file's",
                self.name,
                target.airspeed_m_s,
                target.alt_m,
            )
        return lin

    def set_target(self, target: FlightTarget) -> TrimPoint:
        lin = self._target_trim(self.trims, target)
        self.sdc.set_trim_point(lin.trim)
        self.K_lqr = lqr_gain(lin.A, lin.B, self.Q, self.R)
        self.trim, self.target = lin.trim, target
        self.x_e = np.array(lin.trim.state)
        self.u_e = np.array(lin.trim.inputs)
        self.pinned = target.span
        if self.pinned is not None:
            self.span.hold(self.pinned)
        if self.span_state and self.mode == "manifold":
            self._slope = float(self.sdc.manifold.line_coef[0])  # d xi / d c of the span line
        self._law = None
        if self.span_state or self.pinned is not None:
            self._last_good = None
            self._held = self._pending = None
            self.solver.last = None  # another game's shape: no warm start across
            self.retrims += 1
            return lin.trim
        sdc = self.sdc
        if self._compiled is not None and self.mode == "manifold" and sdc.manifold.kind == "linear":
            from morph_core.kernels.command import game, game_buffer

            tr = sdc.trim
            assert tr is not None  # set_trim_point above
            bias = tr.xi_e - sdc._xi_anchor if sdc.bias_removal else 0.0
            buffer = game_buffer(self.x_e, self.u_e, lin.trim.xi, sdc.manifold.line_coef, bias, tr.c_ref)
            self._law = (game, buffer)
            K = np.ascontiguousarray(self.K_lqr)
            Preload((game, (buffer, K, K[:1], True, self.x_e))).wait()  # loaded here, not in a flight step
        self._last_good = None  # gains of another trim are no fallback here
        self._held = self._pending = None
        self.retrims += 1
        return lin.trim

    # --- control step -----------------------------------------------------------
    def gains(self, x_n: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, str]:
        """(K_u, K_a or None, source) for this state; source "nash", "last_good" or "lqr"."""
        try:
            if self.span_state or self.pinned is not None:
                sol = self._solve_span_game(x_n)
            elif self._compiled is not None and self.solver.solver is solve_nash_compiled:
                self.sdc._require_trim()
                sol = self._compiled.solve(
                    self.solver,
                    self.sdc.checked_state(x_n),
                    self.budget_s if self.realtime else None,
                    self.eps,
                    self.max_iter,
                )
            else:
                pt = self.sdc.at(x_n)
                if self._template is None:  # weights checked once; each step only swaps the dynamics
                    self._template = GameProblem(pt.A, pt.Bu, pt.Ba, self.Q, self.Q, self.R, self.Ra)
                problem = self._template.with_dynamics(pt.A, pt.Bu, pt.Ba)
                sol = self.solver.solve(
                    problem, self.budget_s if self.realtime else None, self.eps, max_iter=self.max_iter
                )
        except (MorphError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            # a state the model refuses, or a bug: in flight either means fall back, never stop
            if str(exc) != self.last_error:
                log.warning("game step failed, falling back: %s", exc)
            self.last_error = str(exc)
            sol = None
        if sol is not None and sol.usable:
            self._last_good = (sol.Ku, sol.Ka)
            return sol.Ku, sol.Ka, "nash"
        if self._last_good is not None:
            self.fallbacks["last_good"] += 1
            return (*self._last_good, "last_good")
        self.fallbacks["lqr"] += 1
        return self.K_lqr, None, "lqr"

    def _solve_span_game(self, x_n: np.ndarray):
        """The game at x_n with the span as a state (or, pinned, the flight player alone)."""
        pt = self.sdc.at(x_n)
        if self.pinned is not None:
            if self._template_pinned is None:
                self._template_pinned = GameProblem(pt.A, pt.Bu, np.zeros((5, 1)), self.Q, self.Q, self.R, np.ones(1))
            problem = self._template_pinned.with_dynamics(pt.A, pt.Bu, np.zeros((5, 1)))
            return self.solver.solve(
                problem, self.budget_s if self.realtime else None, self.eps, max_iter=self.max_iter
            )
        b_xi = pt.Ba[:, 0] / self._slope if self.mode == "manifold" else pt.Ba @ self._a1
        Az, Bz = augment(pt.A, pt.Bu, b_xi)
        Buz, Baz = Bz[:, :2], Bz[:, 2:]
        if self._template is None:
            Qz = np.diag([*self.weights.q, self.weights.r_span])
            Rau = np.diag([0.0, self.own_throttle]) if self.own_throttle > 0 else None
            self._template = GameProblem(Az, Buz, Baz, Qz, Qz, self.R, np.array([self.r_v]), Rau=Rau)
        problem = self._template.with_dynamics(Az, Buz, Baz)
        return self.solver.solve(problem, self.budget_s if self.realtime else None, self.eps, max_iter=self.max_iter)

    def _span_state_command(self, x_n: np.ndarray) -> ActuatorCommand:
        """u = u_e - K_u z, v = -K_a z, z = [x; xi - xi_e]; the span moved by v within its limits."""
        if self.pipelined and self._held is not None:
            Ku, Ka = self._held
            self._pending = x_n
        else:
            Ku, Ka, _ = self.gains(x_n)
            self._held, self._pending = (Ku, Ka), None
        dx = x_n - self.x_e
        assert self.trim is not None  # set_target runs before the first command
        if self.pinned is not None or Ka is None or Ku.shape[1] == 5:  # pinned, or LQR's fallback: span held
            u = self.u_e - Ku[:, :5] @ dx
            span, v = self.span.position, 0.0
        else:
            z = np.append(dx, self.span.position - self.trim.xi)
            u = self.u_e - Ku @ z
            v = -float(Ka[0] @ z)
            span = None
        if not (np.isfinite(u).all() and math.isfinite(v)):
            self.fallbacks["non_finite_command"] += 1
            u = self.u_e - self.K_lqr @ dx
            if not np.isfinite(u).all():
                u = self.u_e
            v = 0.0
            span = self.span.position
        if span is None:
            span = self.span.step(v)
        return actuator_command(float(u[0]), float(u[1]), float(span))

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """The command for x. Pipelined, it applies the gains solved at the previous state and
        leaves the solve at x to :meth:`refresh`, which the loop calls once the command is out."""
        x_n = np.asarray(x, dtype=float)
        if self.span_state or self.pinned is not None:
            return self._span_state_command(x_n)
        compiled = self._law is not None and x_n.shape == (5,)
        dx = None if compiled else x_n - self.x_e  # the compiled command takes x_n itself
        if self.pipelined and self._held is not None:
            Ku, Ka = self._held
            self._pending = x_n
        else:
            Ku, Ka, _ = self.gains(x_n)
            self._held, self._pending = (Ku, Ka), None
        if compiled:  # the same numbers to rounding
            assert self._law is not None  # compiled says so
            fn, cb = self._law
            u0, u1, span = fn(cb, Ku, Ka if Ka is not None else Ku, Ka is not None, x_n)
            if math.isfinite(u0) and math.isfinite(u1) and math.isfinite(span):
                return actuator_command(u0, u1, span)
            dx = x_n - self.x_e  # not finite: the code below counts the fallback and flies LQR
        u = self.u_e - Ku @ dx
        assert self.trim is not None  # set_target runs before the first command
        span = self.trim.xi
        if Ka is not None:
            try:
                span = self.sdc.span_command(x_n, -Ka @ dx)
            except (MorphError, ValueError, FloatingPointError):
                span = self.trim.xi
        if not (np.isfinite(u).all() and math.isfinite(span)):
            self.fallbacks["non_finite_command"] += 1
            u = self.u_e - self.K_lqr @ dx
            span = self.trim.xi
            if not np.isfinite(u).all():
                u = self.u_e
        return ActuatorCommand(float(u[0]), float(u[1]), float(span))

    def solve_check(self, x: Sequence[float]) -> str:
        """ "" if the game converges to a usable pair at x, else why and what the step would fly instead."""
        source = self.gains(np.asarray(x, dtype=float))[2]
        return "" if source == "nash" else f"{self.last_error or 'the game did not converge'}: it would fly on {source}"

    def refresh(self) -> None:
        """Solve the game at the state of the last command, for the next one (pipelined mode)."""
        if self._pending is not None:
            x_n, self._pending = self._pending, None
            Ku, Ka, _ = self.gains(x_n)
            self._held = (Ku, Ka)

    def stats(self) -> dict:
        s = self.solver.stats()
        return {
            "controller": self.name,
            "retrims": self.retrims,
            "model_swaps": self.model_swaps,
            "file_trim_targets": getattr(self, "file_trim_targets", 0),
            "fallbacks": sum(self.fallbacks.values()),
            "fallback_kinds": dict(self.fallbacks),
            "solver": s,
            "iterations": {"median": s.get("iterations_median"), "max": s.get("iterations_max")},
        }
