"""One control step of the coordinated controller in one compiled call: SDC model, game, Nash pair.

``CsdreController.gains`` on the numpy path calls ``SdcModel.at`` (A, B_u, B_a), builds a
``GameProblem`` (S_l = B_l R_l^-1 B_l^T, the gain maps R_l^-1 B_l^T) and runs
``OnlineNash.solve``. At 10 ms steps the Python objects between those calls cost as much as
the arithmetic, so the compiled path does all of it in :func:`step` on the buffers of an
:class:`~morph_core.kernels.sdc.SdcKernel` and a :class:`~morph_core.kernels.nash.Buffers`,
and Python only keeps the books (:class:`autopilot.controllers.nash.OnlineNash`).

The caller's part of the Nash buffer (``Buffers.extra``), for m_a morphing inputs:
R_u's diagonal (2), R_a's (m_a), then R_u^-1 B_u^T (2 x 5), R_a^-1 B_a^T (m_a x 5), K_u (2 x 5),
K_a (m_a x 5) and one flag (K finite). Only diagonal R are handled here (the controller's are).
"""

from __future__ import annotations

import math

from numba import njit

from .nash import (
    FST_EPS,
    FST_NEWTON_THRESHOLD,
    FST_SWITCH,
    IST_HAS_START,
    IST_LIMIT,
    IST_MAX_ITER,
    IST_NEWTON,
    IST_STATUS,
    IST_WAIT,
    RUNNING,
    _views,
    extra_offset,
    final_eig,
    iterate,
)
from .sdc import L_MA, W_A, W_BA, W_BU, sdc_at

N = 5
N_U = 2


def extra_size(m_a: int) -> int:
    return N_U + m_a + 2 * (N_U + m_a) * N + 1


@njit(cache=True, error_model="numpy")
def _gains(fb, P, m_a):
    """K_l = (R_l^-1 B_l^T) P_l into the extra part, and whether every K and P entry is finite."""
    e = extra_offset(N)
    o_gu = e + N_U + m_a
    o_ga = o_gu + N_U * N
    o_ku = o_ga + m_a * N
    o_ka = o_ku + N_U * N
    finite = True
    for r in range(N_U + m_a):
        l = 0 if r < N_U else 1
        src = o_gu + r * N
        dst = o_ku + r * N
        for j in range(N):
            v = 0.0
            for k in range(N):
                v += fb[src + k] * P[l, k, j]
            fb[dst + j] = v
            if not math.isfinite(v):
                finite = False
    for l in range(2):
        for i in range(N):
            for j in range(N):
                if not math.isfinite(P[l, i, j]):
                    finite = False
    fb[o_ka + m_a * N] = 1.0 if finite else 0.0


@njit(cache=True, error_model="numpy")
def symmetrize_pair(S, n):
    """Both players' S = B R^-1 B' made exactly symmetric in place: (S + S') / 2 on the first n rows."""
    for l in range(2):
        for i in range(n):
            for j in range(i + 1, n):
                v = 0.5 * (S[l, i, j] + S[l, j, i])
                S[l, i, j] = v
                S[l, j, i] = v


@njit(cache=True, error_model="numpy")
def _begin(ist, fst, max_iter, limit, has_start, eps, newton, newton_switch, newton_after):
    """A new solve's counters and settings (what nash.solve_nash starts with)."""
    for i in range(ist.size):
        ist[i] = 0
    for i in range(fst.size):
        fst[i] = 0.0
    ist[IST_WAIT], ist[IST_NEWTON] = newton_after, 1 if newton else 0
    ist[IST_MAX_ITER], ist[IST_LIMIT], ist[IST_HAS_START] = max_iter, limit, 1 if has_start else 0
    fst[FST_EPS], fst[FST_SWITCH], fst[FST_NEWTON_THRESHOLD] = eps, newton_switch, math.sqrt(eps)


@njit(cache=True, error_model="numpy")
def step(net, lay, xn, work, fb, ib, max_iter, limit, has_start, eps, newton, newton_switch, newton_after):
    """A(x), B_u, B_a at x_n (into ``work``), then the game's A, S and gain maps into the Nash
    buffer, then a new solve from the pair held there (``has_start``: check it as a warm start;
    else it is a cold start). Returns the status; with a final one the gains are in the extra part."""
    sdc_at(net, lay, xn, work)
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    _begin(ist, fst, max_iter, limit, has_start, eps, newton, newton_switch, newton_after)
    m_a = lay[L_MA]
    e = extra_offset(N)
    o_gu = e + N_U + m_a
    o_ga = o_gu + N_U * N
    for i in range(N):
        for j in range(N):
            A[i, j] = work[W_A + i * N + j]
    # gain maps R^-1 B^T (diagonal R: a division, as nash._inverse_times_transpose)
    for c in range(N_U):
        for i in range(N):
            fb[o_gu + c * N + i] = work[W_BU + i * N_U + c] / fb[e + c]
    for c in range(m_a):
        for i in range(N):
            fb[o_ga + c * N + i] = work[W_BA + i * m_a + c] / fb[e + N_U + c]
    # S_l = B_l (R_l^-1 B_l^T), then symmetrized as nash.GameProblem does
    for i in range(N):
        for j in range(N):
            su = 0.0
            for c in range(N_U):
                su += work[W_BU + i * N_U + c] * fb[o_gu + c * N + j]
            sa = 0.0
            for c in range(m_a):
                sa += work[W_BA + i * m_a + c] * fb[o_ga + c * N + j]
            S[0, i, j] = su
            S[1, i, j] = sa
    symmetrize_pair(S, N)
    iterate(A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch)
    if ist[IST_STATUS] != RUNNING:
        _gains(fb, P, m_a)
    return ist[IST_STATUS]


@njit(cache=True, error_model="numpy")
def cold(fb, ib, m_a, max_iter, limit, eps, newton, newton_switch, newton_after):
    """A new solve from the cold start the caller put in P (the game of the last :func:`step`)."""
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    _begin(ist, fst, max_iter, limit, False, eps, newton, newton_switch, newton_after)
    return resume(fb, ib, m_a)


@njit(cache=True, error_model="numpy")
def resume(fb, ib, m_a):
    """Go on from the held state (after a deadline check); as :func:`step`."""
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    iterate(A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch)
    if ist[IST_STATUS] != RUNNING:
        _gains(fb, P, m_a)
    return ist[IST_STATUS]


@njit(cache=True, error_model="numpy")
def finish(fb, ib, m_a):
    """A solve the caller stopped (deadline, max_iter): the held A_c's eigenvalues and the gains."""
    final_eig(fb, ib)
    P = _views(fb, ib)[3]
    _gains(fb, P, m_a)
