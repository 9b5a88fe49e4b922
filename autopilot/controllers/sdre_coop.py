"""The cooperative (joint) state-dependent Riccati controller: the game's model without the game.

``sdre_coop`` flies exactly what ``csdre_manifold`` flies (the learned model, its SDC factorization
A(x), B_u(x) = g(x_n), the manifold input B_a(x) = Phi(x_n) D with the span from the manifold
coordinate, the same weights Q = Q_u, R_u and R_a, the same trims, pipelining, budgets and fallbacks)
but with one player instead of two: per step the single state-dependent Riccati equation

    A^T P + P A - P (S_u + S_a) P + Q = 0,    S_l = B_l R_l^-1 B_l^T,

i.e. the LQR of [B_u, B_a] with R = blkdiag(R_u, R_a), and u = u_e - R_u^-1 B_u^T P x,
delta = -R_a^-1 B_a^T P x. It minimizes the team cost 1/2 int x'Qx + u'R_u u + delta'R_a delta at the
frozen state; beside the game it separates what "state-dependent" buys from what "Nash" buys.

Solved by Kleinman's iteration (Newton on the Riccati equation): from a stabilizing P_i,
A_c = A - S P_i and P_(i+1) solves A_c^T P + P A_c = -(Q + P_i S P_i), the same symmetric Lyapunov
solve as the game's sweeps (:func:`autopilot.controllers.nash.lyapunov_sym`). Warm-started from the
last step's P while it keeps A_c Hurwitz (quadratic convergence: 1-3 iterations along a flight),
cold-started from scipy's CARE. Stopping rule and budgets are the game's (relative step below eps,
NASH_MAX_ITER in lockstep, NASH_BUDGET in real time); an unconverged, non-stabilizing or non-finite
P is never applied: the last good gains fly, then LQR at the trim (:class:`CsdreController`).
At the trim (x = 0) A(0), B_u, B_a are the learned model's linearization there, so with R_a equal
to ``lqr_learned``'s span weight the gains are that LQR's (the test checks it).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
from scipy.linalg import solve_continuous_are

from morph_core import kernels

from .csdre import GAME_XI_E, CsdreController, GameWeights
from .nash import GameProblem, NashSolution, NashSolveError, OnlineNash, lyapunov_sym


def _max_real_eig(A: np.ndarray) -> float:
    if not np.isfinite(A).all():
        return math.nan
    return float(np.linalg.eigvals(A).real.max())


def joint_residual(problem: GameProblem, P: np.ndarray) -> float:
    """||A^T P + P A - P S P + Q|| / (||A^T P + P A|| + ||P S P|| + ||Q||) (Frobenius), S = S_u + S_a."""
    S = problem.S[0] + problem.S[1]
    PA = P @ problem.A
    terms = (PA + PA.T, P @ S @ P, problem.Qu)
    scale = sum(float(np.linalg.norm(t)) for t in terms)
    res = float(np.linalg.norm(terms[0] - terms[1] + terms[2]))
    return res / scale if scale > 0 else res


def _cold_start(problem: GameProblem) -> np.ndarray:
    """The joint Riccati equation's stabilizing solution from scipy's CARE (symmetrized)."""
    B = np.hstack([problem.Bu, problem.Ba])
    R = np.zeros((B.shape[1], B.shape[1]))
    m = problem.Bu.shape[1]
    R[:m, :m], R[m:, m:] = problem.Ru, problem.Ra
    try:
        P = solve_continuous_are(problem.A, B, problem.Qu, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NashSolveError(f"the joint Riccati equation has no stabilizing solution: {exc}") from exc
    return 0.5 * (P + P.T)


def solve_joint(
    problem: GameProblem,
    start=None,
    *,
    eps: float = 1e-9,
    max_iter: int = 100,
    deadline: float | None = None,
    residuals: bool = True,
    **_solver_options,
) -> NashSolution:
    """The stabilizing solution of the joint Riccati equation (module docstring), as a :class:`NashSolution`
    (P_u = P_a = P; K_u = R_u^-1 B_u^T P, K_a = R_a^-1 B_a^T P) so :class:`OnlineNash` keeps its warm starts,
    budgets and counters. ``start``: (P, anything) from the last step; the game's Newton options do not apply."""
    t0 = time.perf_counter()
    S = problem.S[0] + problem.S[1]
    Q = problem.Qu
    P = None
    if start is not None:
        P0 = np.asarray(start[0], dtype=float)
        if P0.shape == Q.shape and np.isfinite(P0).all() and _max_real_eig(problem.A - S @ P0) < 0.0:
            P = P0
    cold = P is None
    if cold:
        P = _cold_start(problem)
    assert P is not None  # the warm start's or the cold one
    iterations, status = 0, None
    while status is None:
        P_new = lyapunov_sym(problem.A - S @ P, Q + P @ S @ P)
        iterations += 1
        step = float(np.linalg.norm(P_new - P)) / max(1.0, float(np.linalg.norm(P_new)))
        P = P_new
        # the game's stopping rules (Algorithm 3): a relative step below eps, the budget, or trouble
        status = (
            "non_finite"
            if not math.isfinite(step)
            else "converged"
            if step <= eps
            else "deadline"
            if deadline is not None and time.perf_counter() > deadline
            else "max_iter"
            if iterations >= max_iter
            else None
        )
    res = joint_residual(problem, P) if residuals and np.isfinite(P).all() else math.nan
    return NashSolution(
        P,
        P.copy(),
        problem.gain_u @ P,
        problem.gain_a @ P,
        iterations,
        0,
        status == "converged",
        cold,
        res,
        res,
        _max_real_eig(problem.A - S @ P),
        status,
        0,
        time.perf_counter() - t0,
    )


class _PerThread(threading.local):
    """Work arrays per thread and problem size (a flyable check solves on a worker thread)."""

    def __init__(self):
        self.buffers = {}


_local = _PerThread()


def _joint_buffers(n: int):
    from morph_core.kernels import joint as _kj

    b = _local.buffers.get(n)
    if b is None:
        b = _local.buffers[n] = _kj.Buffers(n)
    return b


def solve_joint_compiled(
    problem: GameProblem,
    start=None,
    *,
    eps: float = 1e-9,
    max_iter: int = 100,
    deadline: float | None = None,
    residuals: bool = True,
    **_solver_options,
) -> NashSolution:
    """:func:`solve_joint` with the Hurwitz tests and Kleinman's iterations on the compiled kernel
    (:mod:`morph_core.kernels.joint`): the same control flow and stopping rules, the same iterates to
    rounding. The cold start stays scipy's CARE (:func:`_cold_start`)."""
    from morph_core.kernels import joint as _kj

    t0 = time.perf_counter()
    b = _joint_buffers(problem.n)
    A, Q = problem.A, problem.Qu
    np.add(problem.S[0], problem.S[1], out=b.S)
    P = None
    if start is not None:
        P0 = np.asarray(start[0], dtype=float)
        if P0.shape == Q.shape and _kj.hurwitz_margin(A, b.S, P0, b.work) < 0.0:  # NaN (non-finite) fails
            P = P0
    cold = P is None
    b.P[...] = _cold_start(problem) if cold else P
    limit = 1 if deadline is not None else max_iter
    iterations = 0
    while True:
        code = _kj.kleinman(A, b.S, Q, b.P, b.table, b.iu, b.ju, b.work, min(limit, max_iter - iterations), eps, b.out)
        iterations += int(b.out[0])
        if code == _kj.SINGULAR:
            raise NashSolveError(
                "singular linear system (dgesv info != 0): A_c has eigenvalues summing to "
                "zero, so the Lyapunov equation has no unique solution"
            )
        status = (
            "non_finite"
            if code == _kj.NON_FINITE
            else "converged"
            if code == _kj.CONVERGED
            else "deadline"
            if deadline is not None and time.perf_counter() > deadline
            else "max_iter"
            if iterations >= max_iter
            else None
        )
        if status is not None:
            break
    P = b.P.copy()
    res = joint_residual(problem, P) if residuals and np.isfinite(P).all() else math.nan
    return NashSolution(
        P,
        P.copy(),
        problem.gain_u @ P,
        problem.gain_a @ P,
        iterations,
        0,
        status == "converged",
        cold,
        res,
        res,
        float(_kj.hurwitz_margin(A, b.S, P, b.work)),
        status,
        0,
        time.perf_counter() - t0,
    )


class SdreCoop(CsdreController):
    """``sdre_coop`` behind the one controller interface (module docstring)."""

    def __init__(
        self,
        trims,
        model,
        weights: GameWeights = GameWeights(),
        xi_e: float = GAME_XI_E,
        eps: float = 1e-5,
        budget_s: float = 0.002,
        pipelined: bool = True,
        max_iter: int = 20,
        **span_design,
    ):
        super().__init__(
            trims,
            model,
            "manifold",
            weights,
            xi_e=xi_e,
            eps=eps,
            budget_s=budget_s,
            pipelined=pipelined,
            max_iter=max_iter,
            **span_design,
        )
        self.name = "sdre_coop"
        # MORPH_COMPILED (read here, when the controller is built): the compiled Kleinman iterations
        solver = solve_joint_compiled if kernels.enabled() else solve_joint
        self.solver = OnlineNash(solver=solver, newton=False, residuals=False)
