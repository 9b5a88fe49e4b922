"""``mpc``: a constrained model-predictive controller on the learned model, solved with OSQP.

Every control period dt (MPC_DT, a whole number of the 10 ms physics steps the vehicle calls ``command`` at;
the command is held in between: zero-order hold) the controller solves the quadratic program of
:mod:`.mpc_qp` over N = MPC_HORIZON stages and applies the first move of the plan:

- the model is the learned one (:mod:`.mpc_model`): x' = f(x, xi) + g(x) u with the span ratio as the third
  input, linearized at every stage along the predicted trajectory (the last plan moved on by one period;
  a cold start, at a new target, linearizes at the measured state and re-linearizes along its own plan
  ``COLD_PASSES`` times), discretized exactly for the hold (linear time-varying MPC);
- the cost is J's (the GAME_ weights: Q_u on the state, R_u on elevator and throttle, the same as the
  benchmark's J) plus the span's weight MPC_R_SPAN (J does not charge the span; without a weight the
  span's plan is not unique), about the learned model's own trim of the target (where the model has none, the
  airframe file's, with the model's drift bent to hold it: ``stats()["file_trim_targets"]``);
- the terminal cost is the discrete LQR's Riccati solution at that trim (the same weights, the same hold);
- constraints: every actuator's travel (ELEV_LIMIT, THR_MIN..THR_MAX, span 0..1, read at every solve, so
  the plan respects what the vehicle saturates to) and rate (MPC_ELEV_RATE, MPC_THR_RATE, MPC_SPAN_RATE;
  the span's default is the plant's 0.25 /s), hard; the airspeed floor AIRSPEED_MIN and the alpha ceiling
  MPC_ALPHA_MAX, soft (MPC_SOFT_W); a pinned span (``FlightTarget.xi``) is the span's travel shrunk to it;
- OSQP warm-started from the last plan moved on by one stage (primal and dual); at most MPC_MAX_ITER ADMM
  iterations, in real time also MPC_BUDGET seconds of wall clock; in lockstep no clock is read, so a
  flight repeats exactly.

A solve that does not reach OSQP's "solved" (iteration or time budget spent, a numerical failure, a state
the model cannot evaluate) is never applied: the last good plan flies on, its next move per period, while it
lasts (N periods); then the LQR at the trim (the terminal cost's gain), projected on the same travel and
rate bounds. Each fallback is counted by kind. The first move of an accepted plan is projected onto the
travel and rate bounds exactly (OSQP meets them to its tolerance).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from morph_core.errors import ConfigurationError, ModelUnusableError, MorphError
from morph_core.simlink import ActuatorCommand
from morph_core.trim import TrimPoint

from ..trim_cache import TrimSource
from .base import ActuatorLimits, ControllerBase, FlightTarget
from .mpc_model import LearnedDynamics, zoh
from .mpc_qp import N_U, N_X, HorizonQp, QpSolution

log = logging.getLogger("autopilot.mpc")

PHYSICS_STEP_S = 0.01  # the vehicle calls command() once per 10 ms physics step (the protocol's 100 Hz)
COLD_PASSES = 3  # linearizations of a cold start: at the state, then twice along its own plan
#: the soft airspeed floor sits this far below AIRSPEED_MIN: a target at AIRSPEED_MIN (accepted) is then not on
#: it, where the kink of the penalty at the optimum made OSQP need hundreds of iterations
FLOOR_MARGIN_M_S = 1.0
STATS_WINDOW = 100_000  # solves the iteration and time statistics remember (hours of flight at 10 Hz)


@dataclass(frozen=True)
class MpcSettings:
    """The MPC's design (MPC_* parameters, units as in :data:`autopilot.params.SPECS`)."""

    q: tuple[float, ...]  # state weights on [V, alpha, theta, q, h] (J's Q_u)
    r: tuple[float, float]  # elevator 1/rad^2, throttle 1/%^2 (J's R_u)
    r_span: float = 250.0  # span ratio^-2
    horizon: int = 20  # stages
    dt_s: float = 0.1  # stage length = control period, s
    max_iter: int = 500  # OSQP iterations per solve (lockstep's only budget)
    budget_s: float = 0.004  # wall clock per solve, real time only
    eps: float = 3e-3  # OSQP's absolute and relative tolerance
    elevator_rate_rad_s: float = 1.0
    throttle_rate_pct_s: float = 50.0
    span_rate_per_s: float = 0.25
    alpha_max_rad: float = 0.3  # soft ceiling
    airspeed_min_m_s: float = 30.0  # soft floor
    soft_weight: float = 1e4
    xi_e: float = 0.2  # the span of the trim when the target pins none

    def __post_init__(self) -> None:
        if len(self.q) != N_X or len(self.r) != 2 or min(self.q) < 0 or min(self.r) <= 0 or not self.r_span > 0:
            raise ConfigurationError("mpc: 5 state weights >= 0, 2 input weights > 0 and a span weight > 0")
        if self.horizon < 1 or self.max_iter < 1 or not self.budget_s > 0 or not self.eps > 0:
            raise ConfigurationError("mpc: horizon and iteration budget at least 1, time budget and tolerance > 0")
        if not (self.elevator_rate_rad_s > 0 and self.throttle_rate_pct_s > 0 and self.span_rate_per_s > 0):
            raise ConfigurationError("mpc: every actuator rate limit must be positive")
        if self.substeps < 1 or abs(self.substeps * PHYSICS_STEP_S - self.dt_s) > 1e-9:
            raise ConfigurationError(
                f"mpc: the step MPC_DT must be a whole number of {PHYSICS_STEP_S} s physics steps, got {self.dt_s} s"
            )

    @property
    def substeps(self) -> int:
        """Physics steps per control period: the command is held this many steps."""
        return int(round(self.dt_s / PHYSICS_STEP_S))

    @property
    def rates(self) -> np.ndarray:
        return np.array([self.elevator_rate_rad_s, self.throttle_rate_pct_s, self.span_rate_per_s])

    @property
    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.q, dtype=float), np.array([*self.r, self.r_span], dtype=float)


def travel(limits: ActuatorLimits, xi: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of [elevator, throttle, span] as the vehicle saturates them (crossed throttle limits: the
    maximum, as the saturation gives it); a pinned ξ, ``xi``, shrinks the span's travel to it."""
    thr_hi = limits.throttle_max_pct
    thr_lo = min(limits.throttle_min_pct, thr_hi)
    s_lo, s_hi = (limits.span_min, limits.span_max) if xi is None else (xi, xi)
    return (np.array([-limits.elevator_rad, thr_lo, s_lo]), np.array([limits.elevator_rad, thr_hi, s_hi]))


class MpcController(ControllerBase):
    """The ``mpc`` built-in (module docstring)."""

    name = "mpc"
    uses_model = True

    def __init__(
        self, trims: TrimSource, model, settings: MpcSettings, limits: Callable[[], ActuatorLimits] = ActuatorLimits
    ):
        if model is None:
            raise ModelUnusableError("mpc predicts with the learned model: it needs a bundle")
        if trims.kind != "learned":
            raise ConfigurationError("mpc flies the learned model's own trims: give it a learned trim source")
        self.settings = settings
        self.limits = limits
        self.Q, self.R = settings.weights
        self.qp = HorizonQp(
            settings.horizon, settings.dt_s, self.Q, self.R, np.eye(N_X), settings.soft_weight, settings.eps
        )
        self.realtime = False
        self.trim: TrimPoint | None = None
        self.target: FlightTarget | None = None
        self.fallbacks = {"last_good": 0, "lqr": 0, "non_finite_command": 0}
        self.failures: dict[str, int] = {}
        self.retrims = self.model_swaps = self.solves = self.cold_starts = 0
        self.last_error = ""
        self._iterations: deque[int] = deque(maxlen=STATS_WINDOW)
        # wall clock and this thread's CPU time of each solve and preparation (statistics only)
        self._solve_s: deque[float] = deque(maxlen=STATS_WINDOW)
        self._prepare_s: deque[float] = deque(maxlen=STATS_WINDOW)
        self._solve_cpu_s: deque[float] = deque(maxlen=STATS_WINDOW)
        self._prepare_cpu_s: deque[float] = deque(maxlen=STATS_WINDOW)
        self._u_prev: np.ndarray | None = None  # the last command (absolute), for the rate constraints
        self._held: ActuatorCommand | None = None
        self._tick = 0
        self.file_trim_targets = 0  # targets flown about the airframe file's trim (the model has none there)
        self._bend: np.ndarray | None = None
        self.trims, self.dynamics = trims, LearnedDynamics(model, model.control_airframe(trims.airframe))
        self._reset_plan()

    # --- model and target -----------------------------------------------------
    def set_lockstep(self, lockstep: bool) -> None:
        """Lockstep: the iteration budget alone; real time: MPC_BUDGET of wall clock as well."""
        self.realtime = not lockstep

    def set_model(self, model) -> None:
        """A new learned model between two steps: its trim and dynamics, or TrimError and the old one flies."""
        trims = self.trims.with_model(model)
        found = self._linearization(trims, self.target) if self.target is not None else None  # raises first
        self.trims, self.dynamics = trims, LearnedDynamics(model, model.control_airframe(trims.airframe))
        self.model_swaps += 1
        if found is not None:
            assert self.target is not None  # a linearization is only found for a target
            self._retarget(self.target, *found)

    def _linearization(self, trims: TrimSource, target: FlightTarget):
        """(linearization, from_file): the learned model's trim of the target, or where it has none the airframe
        file's (:func:`~autopilot.learned_trim.trim_or_file`), as the other learned-model controllers fly."""
        from ..learned_trim import trim_or_file

        xi = self.settings.xi_e if target.xi is None else target.xi
        return trim_or_file(trims, target.airspeed_m_s, target.alt_m, xi)

    def set_target(self, target: FlightTarget) -> TrimPoint:
        lin, from_file = self._linearization(self.trims, target)
        self._retarget(target, lin, from_file)
        return lin.trim

    def _retarget(self, target: FlightTarget, lin, from_file: bool = False) -> None:
        s = self.settings
        A = lin.A[None]
        B = np.hstack([lin.B, lin.B_xi])[None]
        Phi, _, GB = zoh(A, B, s.dt_s)
        Qd, Rd = np.diag(self.Q * s.dt_s), np.diag(self.R * s.dt_s)
        P = solve_discrete_are(Phi[0], GB[0], Qd, Rd)
        P = 0.5 * (P + P.T)
        self.K_lqr = np.linalg.solve(Rd + GB[0].T @ P @ GB[0], GB[0].T @ P @ Phi[0])
        self.qp.set_terminal(P)
        self.P_f = P
        self._Phi_e, self._GB_e = Phi[0], GB[0]
        self.trim, self.target = lin.trim, target
        self.x_e = np.array(lin.trim.state)
        self.u_e = np.array([*lin.trim.inputs, lin.trim.xi])
        self.xi_pin = target.xi
        self.retrims += 1
        # about the file's trim, where the learned model has no equilibrium, its drift is bent to hold it (as the
        # other designs' TRIM_SRC 0): every stage's residual less the residual of one held step at the trim
        self._bend = None
        if from_file:
            self.file_trim_targets += 1
            self._bend = self._model_along(np.zeros((1, N_X)), np.zeros((1, N_U)))[2][0]
        self._reset_plan()

    def _reset_plan(self) -> None:
        self._plan: QpSolution | None = None  # the last good plan (deviations about the present trim)
        self._plan_age = 0  # control periods since it was solved
        self._prepared: tuple[np.ndarray, np.ndarray] | None = (
            None  # the next instant's warm start, its model in the QP
        )
        self._tick = 0  # the next command() solves

    # --- control step -----------------------------------------------------------
    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """The held command, or at a control instant (every MPC_DT) the first move of a new plan."""
        tick, self._tick = self._tick, self._tick + 1
        if self._held is not None and tick % self.settings.substeps:
            return self._held
        u = self._control(np.asarray(x, dtype=float))
        self._u_prev = u
        self._held = ActuatorCommand(float(u[0]), float(u[1]), float(u[2]))
        return self._held

    def _bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lo, hi, rate per period), absolute units."""
        lo, hi = travel(self.limits(), self.xi_pin)
        return lo, hi, self.settings.rates * self.settings.dt_s

    def _control(self, x: np.ndarray) -> np.ndarray:
        lo, hi, rate = self._bounds()
        u_prev = self._u_prev
        sol = None
        if x.shape == (N_X,) and np.isfinite(x).all():
            sol = self._solve(x, lo, hi, rate, u_prev)
        if sol is not None:
            self._plan, self._plan_age = sol, 0
            u = self.u_e + sol.U[0]
        elif self._plan is not None and self._plan_age + 1 < self.settings.horizon:
            self._plan_age += 1
            self.fallbacks["last_good"] += 1
            u = self.u_e + self._plan.U[self._plan_age]
        else:
            self._plan = None
            self.fallbacks["lqr"] += 1
            dx = x - self.x_e if x.shape == (N_X,) else np.zeros(N_X)
            u = self.u_e - self.K_lqr @ dx
        if not np.isfinite(u).all():
            self.fallbacks["non_finite_command"] += 1
            u = self.u_e.copy()
        if u_prev is not None:  # exactly within the rate band, then the travel
            u = np.clip(u, u_prev - rate, u_prev + rate)
        return np.clip(u, lo, hi)

    def _solve(self, x: np.ndarray, lo, hi, rate, u_prev) -> QpSolution | None:
        """A plan from state x (absolute), or None (counted by reason) when none can be applied. With a last
        good plan: the feedback phase on the model prepared along it (:meth:`_prepare`, normally done by
        :meth:`refresh` a step earlier); without one: a cold start of ``COLD_PASSES`` linearizations."""
        s, N = self.settings, self.settings.horizon
        t0, c0 = time.perf_counter(), time.thread_time()  # statistics only: never decide anything in lockstep
        deadline = s.budget_s if self.realtime else None
        dx0 = x - self.x_e
        du_prev = None if u_prev is None else u_prev - self.u_e
        soft = (s.airspeed_min_m_s - FLOOR_MARGIN_M_S - self.x_e[0], s.alpha_max_rad - self.x_e[1])
        sol: QpSolution | None = None
        try:
            if self._plan is not None:
                warm = self._prepared if self._prepared is not None else self._prepare()
                self._prepared = None
                passes = 1
            else:  # cold: along the LQR's flight from here
                X, U = self._lqr_rollout(dx0, lo - self.u_e, hi - self.u_e, rate, du_prev)
                warm, passes = self.qp.pack(X, U), COLD_PASSES
                self.cold_starts += 1
                self.qp.set_model(*self._model_along(X[:N], U))
            for i in range(passes):
                if i:  # again along the plan just found
                    assert sol is not None  # the pass before solved
                    self.qp.set_model(*self._model_along(np.vstack([dx0, sol.X[1:N]]), sol.U))
                    warm = (sol.z, sol.y)
                sol = self.qp.solve(
                    dx0,
                    lo - self.u_e,
                    hi - self.u_e,
                    rate,
                    du_prev,
                    *soft,
                    warm,
                    max_iter=s.max_iter,
                    time_limit_s=deadline,
                )
                self._iterations.append(sol.iterations)
                if not sol.solved:
                    break
        except (MorphError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self._failed(exc)
            sol = None
        self.solves += 1
        self._solve_s.append(time.perf_counter() - t0)
        self._solve_cpu_s.append(time.thread_time() - c0)
        if sol is None:
            return None
        if not sol.solved:
            self.last_error = f"OSQP: {sol.status} after {sol.iterations} iterations"
            self._count(sol.status)
            return None
        return sol

    def _prepare(self) -> tuple[np.ndarray, np.ndarray]:
        """The preparation phase of the next control instant: the last good plan moved on to it (its k-th
        stage is now; stages past its end repeat the last), the model linearized along that and written into
        the QP; returns the warm start. Needs no measurement, so :meth:`refresh` runs it a step early."""
        N, plan, k = self.settings.horizon, self._plan, self._plan_age + 1
        assert plan is not None  # both callers check for a last good plan
        Xn = plan.X[np.minimum(np.arange(k, k + N), N)]
        Un = plan.U[np.minimum(np.arange(k, k + N), N - 1)]
        self.qp.set_model(*self._model_along(Xn, Un))
        return self.qp.shifted(plan, k)

    def refresh(self) -> None:
        """The command is out: if the next step is a control instant, its preparation phase now (while the
        plant integrates), so that step only solves."""
        if self._plan is None or self._prepared is not None or self._tick % self.settings.substeps:
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            self._prepared = self._prepare()
        except (MorphError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self._failed(exc)  # the control instant prepares again, or falls back
        self._prepare_s.append(time.perf_counter() - t0)
        self._prepare_cpu_s.append(time.thread_time() - c0)

    def _failed(self, exc: Exception) -> None:
        if str(exc) != self.last_error:
            log.warning("mpc solve failed, falling back: %s", exc)
        self.last_error = str(exc)
        self._count("exception")

    def _lqr_rollout(self, dx0, lo, hi, rate, du_prev) -> tuple[np.ndarray, np.ndarray]:
        """The LQR's flight on the trim's linear model from dx0 (deviations), each input within the travel and
        rate bounds: (X (N+1, 5), U (N, 3)), the start of a cold solve."""
        N = self.settings.horizon
        X, U = np.empty((N + 1, N_X)), np.empty((N, N_U))
        X[0], u_last = dx0, du_prev
        for k in range(N):
            u = -self.K_lqr @ X[k]
            if u_last is not None:
                u = np.clip(u, u_last - rate, u_last + rate)
            U[k] = u_last = np.clip(u, lo, hi)
            X[k + 1] = self._Phi_e @ X[k] + self._GB_e @ U[k]
        return X, U

    def _count(self, reason: str) -> None:
        self.failures[reason] = self.failures.get(reason, 0) + 1

    def _model_along(self, Xn: np.ndarray, Un: np.ndarray):
        """Phi, GB, d of the held steps about the nominal points (deviations Xn (N, 5), Un (N, 3)):
        dx_(k+1) = Phi dx + GB du + d."""
        with np.errstate(all="ignore"):  # a state the model has no numbers for: checked below
            out = self.dynamics.along(Xn + self.x_e, Un + self.u_e, self.x_e, self.u_e, self.settings.dt_s)
        if not all(np.isfinite(v).all() for v in out):
            raise FloatingPointError("the learned model is not finite along the horizon")
        if self._bend is not None:
            Phi, GB, d = out
            return Phi, GB, d - self._bend
        return out

    # --- checks and statistics -------------------------------------------------------
    def solve_check(self, x: Sequence[float]) -> str:
        """ "" if a cold solve at x reaches a plan within the budgets, else why (the flight's plan is kept; the
        next instant prepares its model again)."""
        saved = (self._plan, self._plan_age, self._tick)
        self._plan = self._prepared = None
        try:
            lo, hi, rate = self._bounds()
            sol = self._solve(np.asarray(x, dtype=float), lo, hi, rate, None)
        finally:
            self._plan, self._plan_age, self._tick = saved
        return "" if sol is not None else f"{self.last_error}: it would fly on the last plan or the LQR"

    def stats(self) -> dict:
        it = np.array(self._iterations) if self._iterations else None
        timing = {}
        for key, values in (
            ("solve_time", self._solve_s),
            ("solve_cpu", self._solve_cpu_s),
            ("prepare_time", self._prepare_s),
            ("prepare_cpu", self._prepare_cpu_s),
        ):
            v = np.array(values) if values else None
            timing[f"{key}_median_s"] = None if v is None else float(np.median(v))
            timing[f"{key}_p99_s"] = None if v is None else float(np.percentile(v, 99))
        return {
            "controller": self.name,
            "retrims": self.retrims,
            "model_swaps": self.model_swaps,
            "file_trim_targets": self.file_trim_targets,
            "fallbacks": sum(self.fallbacks.values()),
            "fallback_kinds": dict(self.fallbacks),
            "failures": dict(self.failures),
            "solves": self.solves,
            "cold_starts": self.cold_starts,
            "iterations": {
                "median": None if it is None else float(np.median(it)),
                "max": None if it is None else int(it.max()),
            },
            "solver": timing,
            "compiled": self.dynamics.compiled,
            "horizon": self.settings.horizon,
            "dt_s": self.settings.dt_s,
        }
