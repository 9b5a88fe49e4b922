"""The ADP baseline: morphing as a third input of a model-based actor-critic.

The paper's second comparison ("deformation auxiliary maneuver control by
ADP"): the span joins the flight controls as a third input, u_m = [delta_e,
delta_t, xi], and the model-based reinforcement learning of Greene, Bell,
Nivison and Dixon (IEEE TAC 68(5), 2023) approximates the optimal feedback:

1. tracking error e = x_n - x_e about the target's trim (x_e, u_e, xi_e) of the
   airframe file; mu = u_m - [u_e, xi_e]; e' = F(e) + G(e) mu through a model
   (:mod:`.adp_model`: the airframe file, or the learned DAIML model with the
   span entering through its learned xi-dependence). The target is a set point,
   so the paper's concatenated state [e; x_d] reduces to e;
2. critic V(e) = W_c^T sigma(e) on a polynomial basis (:mod:`.adp_basis`),
   actor mu = -1/2 R^-1 G(e)^T grad sigma(e)^T W_a, cost rate r = e^T Q e + mu^T R mu
   with the game's Q and R_u and ``r_span`` on the span;
3. the paper's update laws with Bellman-error extrapolation
   (:mod:`.adp_learning`) at the current error and at errors of virtual aircraft
   flown through the model (:mod:`.adp_experience`): simulation of experience.

Phases, per target:

- initialization: "lqr" puts the CARE solution of the model's linearization with
  the same weights into the quadratic weights of critic and actor (higher-order
  weights 0: the actor is then LQR with G(e) taken at the state); "zero" starts
  both at 0. From zero the plain laws converged, on the aircraft's linearization,
  to a non-stabilizing solution of the Riccati equation (a closed-loop pole at
  +0.196 1/s, the mirror image of the LQR's -0.196): every solution zeroes the
  Bellman error, and the zero policy is only marginally stable (the altitude
  mode's pole is -3.5e-6 1/s). So a zero start anneals a discount: the Bellman
  error of the discounted problem, delta - lambda V, with lambda falling from
  ``ZERO_START_DISCOUNT`` to 0 over the first ``ANNEAL_FRACTION`` of
  pre-convergence. With a large lambda every policy is admissible and the
  solution unique; it is followed continuously to the undiscounted one;
- pre-convergence by simulation of experience, offline: ``pre_iterations``
  iterations about the trim with a batch of ``pre_points`` virtual aircraft
  (per-iteration gains scaled by the batch size) when the target is set, before
  its first command, and cached per target (``pre_per_step`` > 0 spreads them
  over that many after each command instead, flying the current weights
  meanwhile). A zero start walks the schedule of :mod:`.adp_experience` (near
  the trim with the quadratic weights only and a fast-forgetting critic,
  ``NEAR_BETA``, then outwards); an LQR start already has the quadratic part
  right (for a smooth system the CARE solution is the quadratic term of the
  optimal value) and learns at the full radius from the start;
- online adaptation: ``iterations`` after every ``every``-th command, around the
  current error as well as the trim, the current error's Bellman error
  included. Work after the command is out still costs command time: it keeps
  the autopilot busy between lockstep steps, and the plant's wake-up then
  preempts the autopilot inside the next command's sendto (ten iterations
  after every command made the median step 3.4x fixed-span LQR's).

The command (:meth:`command`) evaluates the actor at the fresh state with the
input matrix G of the last learning step (up to ``every`` samples old), kept as
-1/2 R^-1 G^T times the gradient of the actor's value folded into one tensor per
degree (a few 5-element products per command: the step time through MAVLink is
sensitive to every microsecond of work per step, see above).

Safeguards, after every update (:meth:`_safeguard`): weights that are not
finite or exceed ``w_max`` in norm are replaced by the last good ones and LQR
flies the next command. The actor must keep its linearization about the trim,
A - G(0) R^-1 G(0)^T P_a, with every pole left of -``margin``: once an actor has
passed, an update that breaks this is undone (counted as rejected), because
learning left to itself drifted, in some flights, to a non-stabilizing solution
of the HJB equation and stayed there; before any actor has passed (a zero start)
LQR flies. The actor flies a command only if the critic also decreases along
its model flight at the current error, beyond ``NEAR_RADIUS`` basis scales of the
trim (V > 0 and dV/dt < 0 there: the Bellman
equation says dV/dt = -r). Otherwise, and when a command is not finite, the
command comes from LQR on the airframe's linearization with the same weights
(span as a third input); every such command is counted as a fallback, by kind.
No failure stops the loop.

The span's limits: its command moves towards the actor's span within the rate limit and the travel
(:class:`~.span_state.SpanCommand`, so nothing winds up past the wing), and its weight follows the rate limit
by Bryson's rule from the rate ADP_R_SPAN was chosen for (0.25 /s): r_span (0.25 / rate)^2 on a slower span.
A target that pins the span (a manual span command, a span found stuck) is learned and flown with the span's
weight at PINNED_SPAN_WEIGHT: the actor then leaves the span where it is and elevator and throttle do the
work (the design for the input as it is), with its own pre-converged weights.

Nothing here reads the clock except for statistics; the work per step is a
count of iterations, so a lockstep flight is reproducible.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

from morph_core import kernels
from morph_core.errors import ConfigurationError, MorphError, TrimError
from morph_core.simlink import ActuatorCommand, actuator_command
from morph_core.trim import TrimPoint

from ..trim_cache import TrimSource
from .adp_basis import PolynomialBasis
from .adp_experience import NEAR_FRACTION, NEAR_RADIUS, Experience
from .adp_learning import ActorCritic, AdpGains
from .adp_model import MODEL_KINDS, N_STATE, AdpModel, ErrorDynamics, make_model
from .base import ActuatorLimits, ControllerBase, FlightTarget
from .csdre import GAME_Q, GAME_R, GAME_XI_E
from .lqr import lqr_gain
from .span_state import CONTROL_STEP_S, SpanCommand

log = logging.getLogger("autopilot.adp")

INITS = ("zero", "lqr")
# Basis scales of e = [V, alpha, theta, q, h]: about the largest errors of a target change
# (the paper's start is 5 m/s and 10 m from its target), so each monomial is O(1) there.
ERROR_SCALE = (5.0, 0.1, 0.1, 0.1, 10.0)
ZERO_START_DISCOUNT = 1.0  # 1/s: lambda at the start of a zero start's pre-convergence
ANNEAL_FRACTION = 0.4  # ... falling linearly to 0 over this part of it
NEAR_BETA = 0.3  # critic forgetting near the trim, where the fit is nearly exact (module docstring)
MAX_BETA = 0.5  # cap on a scaled forgetting factor
_BE_WINDOW = 200  # iterations in each Bellman-error statistic
# Real time: a new target's pre-convergence runs this many iterations after each command (~1-2 ms),
# so 400 take 4 s of flight on the LQR-started weights instead of one 0.4-0.9 s stall of the loop.
REALTIME_PRE_ITERATIONS_PER_STEP = 10
_STAT_RING = 60000  # update times kept for statistics (10 min at 100 Hz)
_LEARN_ERRORS = (MorphError, ValueError, FloatingPointError, np.linalg.LinAlgError)
#: the span rate ADP_R_SPAN is a weight for (the plant's default): a slower span costs (this / rate)^2 more
REFERENCE_SPAN_RATE_PER_S = 0.25
#: the span's weight when it is pinned: a span input no actor moves
PINNED_SPAN_WEIGHT = 1e9
#: the offline pre-convergences of fresh learners in this process, by everything they depend on (see
#: AdpController._pre_converged): a campaign flies many cells of one target and model, one after another
_PRE_MEMO: dict[tuple, tuple] = {}
_PRE_MEMO_MAX = 64
PRE_MEMO_HITS = [0]  # how many pre-convergences this process took from the memo

FALLBACK_KINDS = (
    "unstable_linearization",
    "value_not_decreasing",
    "non_finite_weights",
    "weight_norm",
    "non_finite_command",
    "model_error",
)


@dataclass(frozen=True)
class AdpSettings:
    q: tuple[float, ...] = GAME_Q  # state weights on [V, alpha, theta, q, h]
    r: tuple[float, float] = GAME_R  # input weights on [elevator rad, throttle %]
    r_span: float = 500.0  # input weight on the span ratio
    model: str = "learned"  # "airframe" or "learned"
    init: str = "lqr"  # "lqr" or "zero"
    degree: int = 3  # basis: monomials of degree 2..degree
    points: int = 24  # online: extrapolation errors (virtual aircraft) per iteration
    iterations: int = 1  # online: iterations per learning step
    every: int = 50  # online: a learning step after every this many commands
    pre_iterations: int = 400  # pre-convergence iterations per target
    pre_points: int = 200  # pre-convergence: extrapolation errors per iteration
    pre_per_step: int = 0  # 0: pre-converge in set_target; else this many per command
    radius: float = 0.3  # online starts around the current error (basis scales)
    radius_pre: float = 1.0  # starts around the trim (basis scales)
    gains: AdpGains = AdpGains()
    w_max: float = 1e7  # norm bound on either weight vector
    margin: float = 0.02  # 1/s: stability margin of the actor's linearization
    xi_e: float = GAME_XI_E  # span of the trim (and the span input's zero)
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.q) != 5 or len(self.r) != 2 or min(self.q) < 0 or min(self.r) <= 0 or not self.r_span > 0:
            raise ConfigurationError("ADP weights: 5 state weights >= 0, 2 input weights > 0 and a span weight > 0")
        if self.init not in INITS:
            raise ConfigurationError(f"ADP init must be one of {', '.join(INITS)}, got {self.init!r}")
        if self.model not in MODEL_KINDS:
            raise ConfigurationError(f"ADP model must be one of {', '.join(MODEL_KINDS)}, got {self.model!r}")
        if min(self.points, self.pre_points) < 2 or min(self.iterations, self.pre_iterations, self.pre_per_step) < 0:
            raise ConfigurationError("ADP: at least 2 points per iteration, iteration counts >= 0")
        if self.every < 1:
            raise ConfigurationError(f"ADP: a learning step every {self.every} commands is not possible")
        if not (self.radius > 0 and self.radius_pre > 0 and self.w_max > 0 and self.margin >= 0):
            raise ConfigurationError("ADP: radii and the norm bound must be positive, the margin >= 0")


class AdpController(ControllerBase):
    """``adp`` behind the one controller interface."""

    name = "adp"
    uses_model = True

    def __init__(
        self,
        trims: TrimSource,
        learned=None,
        settings: AdpSettings = AdpSettings(),
        limits: ActuatorLimits = ActuatorLimits(),
        xi_now: float | None = None,
    ):
        self.realtime = False  # lockstep until the vehicle says otherwise (set_lockstep)
        self.span = SpanCommand(settings.xi_e if xi_now is None else xi_now, limits)
        slow = max(1.0, (REFERENCE_SPAN_RATE_PER_S / limits.span_rate_per_s) ** 2)
        self._R_free = np.diag([*settings.r, settings.r_span * slow])
        self._R_pinned = np.diag([*settings.r, PINNED_SPAN_WEIGHT])
        self.pinned: float | None = None
        self.trims = trims
        self.settings = settings
        self.model: AdpModel = make_model(settings.model, trims.airframe, learned)
        self._model_of = (settings.model, trims.airframe, learned)  # what made self.model (the memo's key)
        self.basis = PolynomialBasis(ERROR_SCALE, settings.degree)
        self.Q = np.diag(settings.q)
        self.R = self._R_free
        self.trim: TrimPoint | None = None
        self.target: FlightTarget | None = None
        self.learner: ActorCritic | None = None
        self.pre_done = 0  # pre-convergence iterations at this target
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.fallbacks = dict.fromkeys(FALLBACK_KINDS, 0)
        self.retrims = 0
        self.model_swaps = 0
        self.skipped_updates = 0
        self.pre_seconds: float | None = None
        self.rejected_updates = 0
        self.iterations_total = 0  # over every target, pre-convergence included
        self._good_found = False
        self.last_error = ""
        self.policy_ok = False
        self._update_s: deque[float] = deque(maxlen=_STAT_RING)
        self._be_first: list[float] = []
        self._be_recent: deque[float] = deque(maxlen=_BE_WINDOW)
        self._be_log: list[float] | None = None  # the Bellman errors recorded, while a memo entry is made
        self._pending: np.ndarray | None = None
        self._compiled = kernels.enabled()  # the actor's evaluation on the compiled kernel
        # (kernel, its buffer) of the current actor
        self._actor_law: tuple[Callable[[np.ndarray, np.ndarray], Sequence[float]], np.ndarray] | None = None

    # --- model and target -----------------------------------------------------
    def set_model(self, learned) -> None:
        """A new learned model between two steps. The weights stay and keep learning online on
        the new model (no new pre-convergence: model updates arrive in flight, and a
        pre-convergence would hold the loop); pre-converged weights of other targets are dropped.
        A model unusable at the current trim raises, and the old one keeps flying."""
        if self.settings.model != "learned":
            return
        trims = self.trims.with_model(learned)
        model = make_model("learned", trims.airframe, learned)
        lin = dyn = None
        if self.target is not None:
            xi_e = self.settings.xi_e if self.target.xi is None else self.target.xi
            lin = trims.get(self.target.airspeed_m_s, self.target.alt_m, xi_e)  # the new model's trim, if its own
            dyn = ErrorDynamics.at_trim(model, lin.trim)
        self.model, self.trims = model, trims
        self._model_of = ("learned", trims.airframe, learned)
        if lin is not None and lin.trim != self.trim:  # trims from the learned model move with it
            self.K_lqr = lqr_gain(lin.A, np.hstack([lin.B, lin.B_xi]), self.Q, self.R)
            self.trim = lin.trim
            self.x_e = np.array(lin.trim.state)
            self.u_e = np.array([*lin.trim.inputs, lin.trim.xi])
        self._cache.clear()
        self.model_swaps += 1
        if dyn is not None:
            self.dyn = dyn
            self._G_held = dyn.G0
            self.policy_ok = self._linearization_ok()
            self._prepare_actor()

    def set_target(self, target: FlightTarget) -> TrimPoint:
        s = self.settings
        xi_e = s.xi_e if target.xi is None else target.xi
        from ..learned_trim import trim_or_file

        lin, from_file = trim_or_file(self.trims, target.airspeed_m_s, target.alt_m, xi_e)  # none: the file's
        self.file_trim_targets = getattr(self, "file_trim_targets", 0) + int(from_file)
        self.pinned = target.xi
        self.R = self._R_free if target.xi is None else self._R_pinned
        if self.pinned is not None:
            self.span.hold(self.pinned)
        try:
            dyn = ErrorDynamics.at_trim(self.model, lin.trim)
            P = solve_continuous_are(dyn.A, dyn.G0, self.Q, self.R) if s.init == "lqr" else None
        except (*_LEARN_ERRORS,) as exc:
            raise TrimError(f"the ADP's {self.model.name} model is unusable at this trim: {exc}") from None
        self.K_lqr = lqr_gain(lin.A, np.hstack([lin.B, lin.B_xi]), self.Q, self.R)  # the fallback
        self.dyn = dyn
        self.trim, self.target = lin.trim, target
        self.x_e = np.array(lin.trim.state)
        self.u_e = np.array([*lin.trim.inputs, lin.trim.xi])
        self.key = (
            round(lin.trim.airspeed_m_s * 100),
            round(lin.trim.alt_m * 100),
            round(xi_e * 1e6),
            self.pinned is not None,
        )
        w0 = self.basis.weights_from_matrix(P) if P is not None else np.zeros(self.basis.p)
        self.learner = ActorCritic(self.basis, self.Q, self.R, s.gains, w0, w0)
        self.experience = Experience(s.points, ERROR_SCALE, s.radius_pre, s.radius, s.seed)
        self.pre_experience = Experience(s.pre_points, ERROR_SCALE, s.radius_pre, s.radius, s.seed + 1)
        self.pre_done = 0
        self.commands = 0
        if self.key in self._cache:
            self._set_weights(self._cache[self.key])
            self.pre_done = s.pre_iterations
        self._G_held = dyn.G0
        self._pending = None
        self._last_good = self._weights()
        self.policy_ok = self._good_found = self._linearization_ok()
        self._prepare_actor()
        if self._pre_chunk() == 0 and self.pre_done < s.pre_iterations:
            self._pending = np.zeros(N_STATE)  # offline: before the first command here
            self.refresh()
        self.retrims += 1
        return lin.trim

    def set_lockstep(self, lockstep: bool) -> None:
        """In real time a new target's pre-convergence is spread over the steps (never one long stall)."""
        self.realtime = not lockstep

    def _pre_chunk(self) -> int:
        """Pre-convergence iterations per step; 0: all of them before the first command (lockstep)."""
        s = self.settings
        return s.pre_per_step or (REALTIME_PRE_ITERATIONS_PER_STEP if self.realtime else 0)

    # --- control step -----------------------------------------------------------
    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """The actor at x with the input matrix of the last learning step; LQR when it is not flown."""
        x_n = np.asarray(x, dtype=float)
        e = x_n - self.x_e
        self._pending = e
        if self.policy_ok:
            if self._actor_law is not None:  # compiled: the same numbers to rounding
                fn, cb = self._actor_law
                u = fn(cb, x_n)
            else:
                with np.errstate(invalid="ignore", over="ignore"):  # a non-finite actor is caught below
                    u = (self.u_e + self._actor(e)).tolist()
            if all(map(math.isfinite, u)):
                return self._with_span(*u)
            self.fallbacks["non_finite_command"] += 1
        u = (self.u_e - self.K_lqr @ e).tolist()
        if not all(map(math.isfinite, u)):
            u = self.u_e.tolist()
        return self._with_span(*u)

    def _with_span(self, elevator: float, throttle: float, xi: float) -> ActuatorCommand:
        """The span moved towards the ξ asked for, within its rate and travel; held where it is pinned."""
        if self.pinned is not None:
            return actuator_command(elevator, throttle, self.pinned)
        return actuator_command(elevator, throttle, self.span.step((xi - self.span.position) / CONTROL_STEP_S))

    def refresh(self) -> None:
        """The command is out: learn (pre-convergence first, then online every ``every`` commands),
        check the weights, and prepare G and the policy decision for the next command."""
        if self._pending is None or self.learner is None:
            return
        e, self._pending = self._pending, None
        s = self.settings
        pre = self.pre_done < s.pre_iterations
        if not pre:
            self.commands += 1
            if self.commands % s.every:
                return  # no learning step: nothing to do
        t0 = time.perf_counter()
        if not np.isfinite(e).all():
            self.skipped_updates += 1
            return
        remaining = s.pre_iterations - self.pre_done
        chunk = self._pre_chunk()
        n_iter = (remaining if chunk == 0 else min(chunk, remaining)) if pre else s.iterations
        try:
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):  # the safeguard checks
                fresh = pre and chunk == 0 and self.pre_done == 0  # the whole pre-convergence, offline
                batch = self._pre_converged(e, n_iter) if fresh else self._learn(e, pre, n_iter)
        except _LEARN_ERRORS as exc:
            if str(exc) != self.last_error:
                log.warning("ADP update failed, back to the last good weights: %s", exc)
            self.last_error = str(exc)
            self.fallbacks["model_error"] += 1
            self._set_weights(self._last_good)
            batch = None
        self._safeguard(batch, e)
        if pre and self.pre_done >= s.pre_iterations and self.policy_ok:
            self._cache[self.key] = self._weights()
        if pre and chunk == 0:
            self.pre_seconds = time.perf_counter() - t0  # offline: not a control step's work
        else:
            self._update_s.append(time.perf_counter() - t0)

    # --- helpers ------------------------------------------------------------------
    def _learn(self, e: np.ndarray, pre: bool, n_iter: int):
        """``n_iter`` iterations of the update laws; the batch of the last one (row 0: e).

        Pre-convergence uses its own, larger batch of virtual aircraft; its per-iteration gains
        (forgetting, actor) are the online ones scaled by the ratio of the batch sizes."""
        s, g = self.settings, self.settings.gains
        exp = self.pre_experience if pre else self.experience
        scale = s.pre_points / s.points if pre else 1.0
        beta, ka1 = min(MAX_BETA, g.beta * scale), min(1.0, g.ka1 * scale)
        batch = None
        assert self.learner is not None  # set_target makes it before any step or check runs
        for _ in range(n_iter):
            # the schedule's fraction: a zero start walks it, an LQR start is at the full radius at once
            f = (self.pre_done / s.pre_iterations if s.init == "zero" else 1.0) if pre else None
            E = exp.batch(e, f)
            F, G = self.dyn.evaluate(E)
            batch = self.learner.bellman(E, F, G, self._discount(f))
            near = f is not None and f < NEAR_FRACTION  # f is None off pre-convergence
            self.learner.update(
                batch,
                current=not pre,
                active=self.basis.n_quadratic if near else None,
                beta=NEAR_BETA if near else beta,
                ka1=ka1,
            )
            exp.advance(batch.edot[1:], e, f)
            self._record_be(float(np.abs(batch.delta[1:]).mean()))
            self.pre_done += pre
            self.iterations_total += 1
        if batch is None or pre:  # G and the checks at the current error
            F, G = self.dyn.evaluate(e[None, :])
            batch = self.learner.bellman(e[None, :], F, G)
        return batch

    def _pre_converged(self, e: np.ndarray, n_iter: int):
        """:meth:`_learn` of a whole pre-convergence from a fresh learner, or, when this process did one with
        the same inputs before, its outcome: the learner's weights and iteration count, the virtual
        aircraft's state and the Bellman errors recorded, put back as the loop leaves them (the same
        numbers: the loop depends on nothing else; ``tests/test_adp.py`` compares two flights bit for bit)."""
        assert self.learner is not None  # set_target makes it before any step or check runs
        ac, kind, airframe, learned = self.learner, *self._model_of
        key = (
            kernels.enabled(),
            repr(self.settings),
            kind,
            id(airframe),
            id(learned),
            *(np.asarray(a, dtype=float).tobytes() for a in (self.dyn.x_e, self.dyn.u_e, ac.Q, ac.R, ac.Wc, ac.Wa)),
            ac.info.tobytes(),
            float(self.dyn.xi_e),
            e.tobytes(),
            n_iter,
        )
        hit = _PRE_MEMO.get(key)
        if hit is None:
            self._be_log = []
            try:
                batch = self._learn(e, True, n_iter)
                logged = tuple(self._be_log)
            finally:
                self._be_log = None
            if len(_PRE_MEMO) >= _PRE_MEMO_MAX:
                _PRE_MEMO.pop(next(iter(_PRE_MEMO)))
            # the airframe and the learned model ride along: alive, their ids in the key cannot be reused
            _PRE_MEMO[key] = (self._weights(), ac.iterations, self.pre_experience.snapshot(), logged, airframe, learned)
            return batch
        weights, iterations, snap, logged = hit[:4]
        self._set_weights(weights)
        ac.iterations = iterations
        self.pre_experience.restore(snap)
        for be in logged:
            self._record_be(be)
        self.pre_done += n_iter
        self.iterations_total += n_iter
        PRE_MEMO_HITS[0] += 1
        F, G = self.dyn.evaluate(e[None, :])  # as _learn ends a pre-convergence: the batch at the error
        return self.learner.bellman(e[None, :], F, G)

    def _discount(self, f: float | None) -> float:
        if f is None or self.settings.init != "zero":
            return 0.0
        return ZERO_START_DISCOUNT * max(0.0, 1.0 - f / ANNEAL_FRACTION)

    def _weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ac = self.learner
        assert ac is not None  # set_target makes it before any step or check runs
        return ac.Wc.copy(), ac.Wa.copy(), ac.info.copy()

    def _set_weights(self, w: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        assert self.learner is not None  # set_target makes it before any step or check runs
        self.learner.Wc, self.learner.Wa, self.learner.info = (a.copy() for a in w)

    def _record_be(self, be: float) -> None:
        if self._be_log is not None:
            self._be_log.append(be)
        if len(self._be_first) < _BE_WINDOW:
            self._be_first.append(be)
        self._be_recent.append(be)

    def _weights_bounded(self) -> bool:
        ac = self.learner
        assert ac is not None  # set_target makes it before any step or check runs
        return bool(max(np.linalg.norm(ac.Wc), np.linalg.norm(ac.Wa)) <= self.settings.w_max)

    def _safeguard(self, batch, e: np.ndarray) -> None:
        """Check the weights after an update and decide what flies the next command.

        Non-finite or unbounded weights: back to the last good ones, and LQR flies the next
        command. An update that makes a good actor fail the stability check is undone (counted
        as rejected; the restored actor flies), so learning cannot wander off to a
        non-stabilizing solution; before any actor has passed (a zero start), LQR flies."""
        ac = self.learner
        assert ac is not None  # set_target makes it before any step or check runs
        bad = None
        if not ac.weights_finite():
            bad = "non_finite_weights"
        elif not self._weights_bounded():
            bad = "weight_norm"
        if bad is not None:
            self._set_weights(self._last_good)
            self.fallbacks[bad] += 1
            self.policy_ok = False
            self._prepare_actor()
            return
        if batch is not None and np.isfinite(batch.G[0]).all():
            self._G_held = batch.G[0]
        lin_ok = self._linearization_ok()
        if not lin_ok and self._good_found:
            self._set_weights(self._last_good)
            self.rejected_updates += 1
            lin_ok, batch = True, None  # the restored weights passed when they were kept
        if lin_ok:
            self._last_good = self._weights()
            self._good_found = True
        decreasing = batch is None or self._value_decreasing(batch, e)
        self.policy_ok = lin_ok and decreasing
        self._prepare_actor()
        if not lin_ok:
            self.fallbacks["unstable_linearization"] += 1
        elif not decreasing:
            self.fallbacks["value_not_decreasing"] += 1

    def _prepare_actor(self) -> None:
        """The actor for the command: e -> -1/2 R^-1 G^T grad V_a(e) as folded tensors."""
        assert self.learner is not None  # set_target makes it before any step or check runs
        self._actor = self.basis.form(self.learner.Wa).times_gradient(-0.5 * self.learner.R_inv @ self._G_held.T)
        if self._compiled:
            from morph_core.kernels.command import polynomial, polynomial_buffer

            first = self._actor_law is None
            buffer = polynomial_buffer(self.x_e, self.u_e, self._actor.terms)
            self._actor_law = (polynomial, buffer)
            if first:  # loaded here, not in a flight step
                kernels.preload(polynomial, buffer, self.x_e)

    def _linearization_ok(self) -> bool:
        """The actor's linearization about the trim has every pole left of -margin."""
        ac = self.learner
        assert ac is not None  # set_target makes it before any step or check runs
        if not (ac.weights_finite() and self._weights_bounded()):
            return False
        G0 = self.dyn.G0
        A_cl = self.dyn.A - G0 @ ac.R_inv @ G0.T @ self.basis.matrix_from_weights(ac.Wa)
        try:
            return bool(np.linalg.eigvals(A_cl).real.max() < -self.settings.margin)
        except np.linalg.LinAlgError:
            return False

    def _value_decreasing(self, batch, e: np.ndarray) -> bool:
        """At the current error (batch row 0): V > 0 and dV/dt < 0 along the actor's model flight.

        Only beyond ``NEAR_RADIUS`` basis scales of the trim: nearer, the linearization check
        already decides, and a critic that is a Lyapunov function there only to within its fit
        would turn sensor noise into fallbacks."""
        ac = self.learner
        assert ac is not None  # set_target makes it before any step or check runs
        if not np.abs(e / self.basis.scale).max() > NEAR_RADIUS:
            return True
        v_dot = float((batch.grads[0] @ batch.edot[0]) @ ac.Wc)
        return float(ac.Wc @ self.basis.values(e)) > 0.0 and v_dot < 0.0

    def stats(self) -> dict:
        ups = np.array(self._update_s) if self._update_s else None
        return {
            "controller": self.name,
            "retrims": self.retrims,
            "model_swaps": self.model_swaps,
            "file_trim_targets": getattr(self, "file_trim_targets", 0),
            "fallbacks": sum(self.fallbacks.values()),
            "fallback_kinds": dict(self.fallbacks),
            "model": self.settings.model,
            "init": self.settings.init,
            "basis": self.basis.describe(),
            "iterations_total": self.iterations_total,
            "pre_iterations_done": self.pre_done,
            "skipped_updates": self.skipped_updates,
            "pre_convergence_s": self.pre_seconds,
            "rejected_updates": self.rejected_updates,
            "bellman_error": {
                "first": float(np.mean(self._be_first)) if self._be_first else None,
                "recent": float(np.mean(self._be_recent)) if self._be_recent else None,
            },
            "solver": None
            if ups is None
            else {"solve_time_median_s": float(np.median(ups)), "solve_time_p99_s": float(np.percentile(ups, 99))},
            "iterations": {"median": None, "max": None},
        }
