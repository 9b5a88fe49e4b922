"""Kleinman's iteration on the joint Riccati equation, compiled (the loop of ``sdre_coop.solve_joint``).

:mod:`autopilot.controllers.sdre_coop` documents the method: from a stabilizing P,
A_c = A - S P and the next P solves A_c^T P + P A_c = -(Q + P S P), in the n(n+1)/2
symmetric unknowns (the game's Lyapunov map, :func:`morph_core.kernels.nash.lyapunov_table`).
What differs from the numpy path is at rounding level only, as in :mod:`.nash`: products
in index order instead of BLAS, the elimination of :func:`.nash.lu_solve`, the
eigenvalues of :func:`.nash.max_real_eig`. Nothing is allocated per iteration; a
wall-clock deadline is checked by the caller between calls of ``limit`` iterations.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .nash import _neg_lyap, lu_solve, lyapunov_table, max_real_eig, positive_definite

# status (returned by kleinman)
RUNNING, CONVERGED, NON_FINITE, SINGULAR, NOT_HURWITZ = range(5)


@njit(cache=True, error_model="numpy")
def _closed_loop(A, S, P, Ac, SP):
    """SP = S P and A_c = A - S P."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            v = 0.0
            for k in range(n):
                v += S[i, k] * P[k, j]
            SP[i, j] = v
            Ac[i, j] = A[i, j] - v


@njit(cache=True, error_model="numpy")
def hurwitz_margin(A, S, P, work):
    """max Re eig(A - S P) (NaN for a non-finite P): negative means P stabilizes the pair."""
    n = A.shape[0]
    Ac = work[: n * n].reshape((n, n))
    SP = work[n * n : 2 * n * n].reshape((n, n))
    at = 2 * n * n
    _closed_loop(A, S, P, Ac, SP)
    ew = work[at : at + (n + 1) * n].reshape((n + 1, n))
    at += (n + 1) * n
    return max_real_eig(Ac, ew, work[at : at + n], work[at + n : at + 2 * n])


@njit(cache=True, error_model="numpy")
def work_size(n):
    m = n * (n + 1) // 2
    return 2 * n * n + (n + 1) * n + 2 * n + m * m + m + 2 * n * n


@njit(cache=True, error_model="numpy")
def kleinman(A, S, Q, P, table, iu, ju, work, limit, eps, out, check=False):
    """At most ``limit`` Kleinman iterations from P (overwritten with each iterate). ``out`` gets
    [iterations done, the last relative step ||P_new - P||_F / max(1, ||P_new||_F)]. Returns the
    status: CONVERGED (step <= eps), NON_FINITE, SINGULAR (the Lyapunov system; the caller raises),
    or RUNNING (``limit`` reached: the caller checks its deadline and budget).

    ``check`` (the caller's promise that Q is positive definite): P is a start not yet known to
    stabilize, and the first iteration's Lyapunov equation is its test (Lyapunov's theorem: with
    Q + P S P > 0 the solution is unique and positive definite exactly when A - S P is Hurwitz, as
    :func:`hurwitz_margin` < 0 says); NOT_HURWITZ, with P untouched, when it fails."""
    n = A.shape[0]
    m = iu.size
    Ac = work[: n * n].reshape((n, n))
    SP = work[n * n : 2 * n * n].reshape((n, n))
    at = 2 * n * n + (n + 1) * n + 2 * n
    M = work[at : at + m * m].reshape((m, m))
    at += m * m
    rhs = work[at : at + m].reshape((m, 1))
    at += m
    Pn = work[at : at + n * n].reshape((n, n))
    done = 0
    while done < limit:
        _closed_loop(A, S, P, Ac, SP)
        for c in range(m):  # vech(Q + P S P): P (S P), upper triangle
            i, j = iu[c], ju[c]
            v = 0.0
            for k in range(n):
                v += P[i, k] * SP[k, j]
            rhs[c, 0] = v + Q[i, j]
        _neg_lyap(Ac, table, M, 0, 0, 1.0)
        if not lu_solve(M, rhs):
            out[0] = done
            return NOT_HURWITZ if check else SINGULAR  # singular: A - S P is not Hurwitz
        for c in range(m):
            Pn[iu[c], ju[c]] = rhs[c, 0]
            Pn[ju[c], iu[c]] = rhs[c, 0]
        if check:
            check = False
            if not positive_definite(Pn, work[at + n * n : at + 2 * n * n].reshape((n, n))):
                out[0] = done
                return NOT_HURWITZ
        d2 = 0.0
        p2 = 0.0
        for i in range(n):
            for j in range(n):
                d = Pn[i, j] - P[i, j]
                d2 += d * d
                p2 += Pn[i, j] * Pn[i, j]
                P[i, j] = Pn[i, j]
        done += 1
        step = math.sqrt(d2) / max(1.0, math.sqrt(p2))
        out[0] = done
        out[1] = step
        if not math.isfinite(step):
            return NON_FINITE
        if step <= eps:
            return CONVERGED
    return RUNNING


class Buffers:
    """The work arrays of one problem size (n states)."""

    def __init__(self, n: int):
        iu, ju = np.triu_indices(n)
        self.n = n
        self.iu, self.ju = iu.astype(np.int64), ju.astype(np.int64)
        self.table = lyapunov_table(n)
        self.work = np.zeros(work_size(n))
        self.out = np.zeros(2)
        self.S = np.zeros((n, n))
        self.P = np.zeros((n, n))
