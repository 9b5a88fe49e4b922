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
import time

import numpy as np
from scipy.linalg import solve_continuous_are

from .csdre import CsdreController, GameWeights, GAME_XI_E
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


def solve_joint(problem: GameProblem, start=None, *, eps: float = 1e-9, max_iter: int = 100,
                deadline: float | None = None, residuals: bool = True, **_solver_options) -> NashSolution:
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
        B = np.hstack([problem.Bu, problem.Ba])
        R = np.zeros((B.shape[1], B.shape[1]))
        m = problem.Bu.shape[1]
        R[:m, :m], R[m:, m:] = problem.Ru, problem.Ra
        try:
            P = solve_continuous_are(problem.A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise NashSolveError(f"the joint Riccati equation has no stabilizing solution: {exc}") from exc
        P = 0.5 * (P + P.T)
    iterations, status = 0, None
    while status is None:
        P_new = lyapunov_sym(problem.A - S @ P, Q + P @ S @ P)
        iterations += 1
        step = float(np.linalg.norm(P_new - P)) / max(1.0, float(np.linalg.norm(P_new)))
        P = P_new
        # the game's stopping rules (Algorithm 3): a relative step below eps, the budget, or trouble
        status = ("non_finite" if not math.isfinite(step) else "converged" if step <= eps else
                  "deadline" if deadline is not None and time.perf_counter() > deadline else
                  "max_iter" if iterations >= max_iter else None)
    res = joint_residual(problem, P) if residuals and np.isfinite(P).all() else math.nan
    return NashSolution(P, P.copy(), problem.gain_u @ P, problem.gain_a @ P, iterations, 0, status == "converged",
                        cold, res, res, _max_real_eig(problem.A - S @ P), status, 0, time.perf_counter() - t0)


class SdreCoop(CsdreController):
    """``sdre_coop`` behind the one controller interface (module docstring)."""

    def __init__(self, trims, model, weights: GameWeights = GameWeights(), xi_e: float = GAME_XI_E,
                 eps: float = 1e-5, budget_s: float = 0.002, pipelined: bool = True, max_iter: int = 20):
        super().__init__(trims, model, "manifold", weights, xi_e=xi_e, eps=eps, budget_s=budget_s,
                         pipelined=pipelined, max_iter=max_iter)
        self.name = "sdre_coop"
        self.solver = OnlineNash(solver=solve_joint, newton=False, residuals=False)
