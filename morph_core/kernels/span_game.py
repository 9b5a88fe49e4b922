"""One control step of the span-state designs in one compiled call: SDC model, z = [x; xi], the solve, the gains.

``csdre_manifold``, ``csdre_paper`` and ``sdre_coop`` fly the span as a state of the design
(:mod:`autopilot.controllers.span_state`): per step the numpy path calls ``SdcModel.at``, augments
(A, B_u, B_a) to the six-state game z = [x; xi], builds a ``GameProblem`` (S_l = B_l R_l^-1 B_l^T, the
gain maps R_l^-1 B_l^T) and runs ``OnlineNash.solve`` (the Nash pair's Lyapunov sweeps, or Kleinman's
iteration on the joint Riccati equation for ``sdre_coop``). At 10 ms steps the Python objects between those
calls cost more than the arithmetic, so :func:`step` (the game) and :func:`joint_step` (the joint
equation) do all of it on the buffers of an :class:`~morph_core.kernels.sdc.SdcKernel` and a
:class:`~morph_core.kernels.nash.Buffers` of six states; Python keeps only the books
(:class:`autopilot.controllers.nash.OnlineNash`), the cold start's CAREs (scipy) and a wall-clock
deadline in real time (checked between two iterates, as the numpy path checks it).

The augmentation (the numpy path's ``span_state.augment``): A_z = [[A(x), b_xi], [0, 0]] with
b_xi = B_a[:, 0] / (d xi / d c) (manifold, rank 1) or B_a (d a / d xi) (paper), B_u,z = [B_u; 0],
B_a,z = [0; 1]; R_u, r_v diagonal.

The caller's part of the Nash buffer (``Buffers.extra``, offsets ``E_*``): R_u's diagonal (2), r_v,
the kind of b_xi (0: divide by the slope, 1: the dot with d a / d xi), the slope, the gain maps
R_u^-1 B_u,z^T (2 x 6) and r_v^-1 B_a,z^T (1 x 6), K_u (2 x 6), K_a (1 x 6), one flag (K and P finite),
then the joint equation's S = S_u + S_a (6 x 6), its two outputs and work, and d a / d xi (m_a).

The same numbers as the numpy path to rounding (products in index order, the eliminations and
eigenvalues of :mod:`.nash`); ``tests/test_kernels_span.py`` holds the tolerance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import joint as _kj
from . import nash as _kn
from .game import _begin, symmetrize_pair
from .nash import (
    CONVERGED,
    FST_MAX_REAL_EIG,
    IST_HAS_START,
    IST_ITERATIONS,
    IST_LIMIT,
    IST_LYAP_CHECK,
    IST_MAX_ITER,
    IST_STATUS,
    MAX_ITER,
    NEED_COLD,
    NON_FINITE,
    RUNNING,
    SINGULAR,
    _views,
    extra_offset,
    final_eig,
    iterate,
)
from .sdc import L_MA, W_A, W_BA, W_BU, sdc_at

N = 5  # the aircraft's states
NZ = 6  # the game's: z = [x; xi]
N_U = 2
_M = NZ * (NZ + 1) // 2
JOINT_WORK = 2 * NZ * NZ + (NZ + 1) * NZ + 2 * NZ + _M * _M + _M + 2 * NZ * NZ  # joint.work_size(NZ)

E_RU = 0
E_RV = 2
E_KIND = 3
E_SLOPE = 4
E_QPD = 5  # 1: Q_u and Q_a are positive definite (the start's Hurwitz test is then the first sweep's)
E_GU = 6
E_GA = E_GU + N_U * NZ
E_KU = E_GA + NZ
E_KA = E_KU + N_U * NZ
E_FINITE = E_KA + NZ
E_SJ = E_FINITE + 1
E_OUT = E_SJ + NZ * NZ
E_JW = E_OUT + 2
E_A1 = E_JW + JOINT_WORK


def extra_size(m_a: int) -> int:
    return E_A1 + m_a


def buffers(Qz, r_u, r_v: float, slope: float | None, a1) -> _kn.Buffers:
    """The Nash buffer of the span-state game with its constants: Q_z (both players'), R_u's diagonal, r_v,
    and b_xi's map (``slope``, d xi / d c of the manifold's span line, or ``a1``, d a / d xi of the paper's)."""
    m_a = 1 if a1 is None else len(a1)
    b = _kn.Buffers(NZ, extra=extra_size(m_a))
    b.Q[0] = b.Q[1] = Qz
    e = b.extra
    try:
        np.linalg.cholesky(Qz)
        e[E_QPD] = 1.0
    except np.linalg.LinAlgError:  # a weight of 0: the eigenvalue test
        e[E_QPD] = 0.0
    e[E_RU : E_RU + N_U] = r_u
    e[E_RV] = r_v
    if a1 is None:
        e[E_KIND], e[E_SLOPE] = 0.0, slope
    else:
        e[E_KIND] = 1.0
        e[E_A1 : E_A1 + m_a] = a1
    return b


@njit(cache=True, error_model="numpy")
def _build(net, lay, xn, work, fb):
    """A(x), B_u, B_a at x_n (into ``work``), then A_z, S_u, S_a and the gain maps into the Nash buffer."""
    sdc_at(net, lay, xn, work)
    m_a = lay[L_MA]
    e = extra_offset(NZ)
    o_a, o_s = _kn.float_offsets(NZ)[0:2]
    A = fb[o_a : o_a + NZ * NZ].reshape((NZ, NZ))
    S = fb[o_s : o_s + 2 * NZ * NZ].reshape((2, NZ, NZ))
    kind = fb[e + E_KIND]
    slope = fb[e + E_SLOPE]
    for i in range(N):
        for j in range(N):
            A[i, j] = work[W_A + i * N + j]
        if kind == 0.0:
            b = work[W_BA + i * m_a] / slope
        else:
            b = 0.0
            for c in range(m_a):
                b += work[W_BA + i * m_a + c] * fb[e + E_A1 + c]
        A[i, N] = b
    for j in range(NZ):
        A[N, j] = 0.0
    # gain maps R^-1 B^T (diagonal R: a division, as nash._inverse_times_transpose), from B_u,z = [B_u; 0] and
    # B_a,z = [0; 1]; the products with their zeros are kept, so a NaN in B_u spreads as on the numpy path
    for c in range(N_U):
        for i in range(NZ):
            b = work[W_BU + i * N_U + c] if i < N else 0.0
            fb[e + E_GU + c * NZ + i] = b / fb[e + E_RU + c]
    for i in range(NZ):
        fb[e + E_GA + i] = (1.0 if i == N else 0.0) / fb[e + E_RV]
    # S_l = B_l (R_l^-1 B_l^T), then symmetrized as nash.GameProblem does
    for i in range(NZ):
        for j in range(NZ):
            su = 0.0
            for c in range(N_U):
                b = work[W_BU + i * N_U + c] if i < N else 0.0
                su += b * fb[e + E_GU + c * NZ + j]
            S[0, i, j] = su
            S[1, i, j] = (1.0 if i == N else 0.0) * fb[e + E_GA + j]
    symmetrize_pair(S, NZ)


@njit(cache=True, error_model="numpy")
def _gains(fb, Pu, Pa):
    """K_u = (R_u^-1 B_u,z^T) P_u, K_a = (r_v^-1 B_a,z^T) P_a into the extra part, and whether every K and P
    entry is finite."""
    e = extra_offset(NZ)
    finite = True
    for r in range(N_U + 1):
        src = e + (E_GU + r * NZ if r < N_U else E_GA)
        dst = e + (E_KU + r * NZ if r < N_U else E_KA)
        P = Pu if r < N_U else Pa
        for j in range(NZ):
            v = 0.0
            for k in range(NZ):
                v += fb[src + k] * P[k, j]
            fb[dst + j] = v
            if not math.isfinite(v):
                finite = False
    for i in range(NZ):
        for j in range(NZ):
            if not (math.isfinite(Pu[i, j]) and math.isfinite(Pa[i, j])):
                finite = False
    fb[e + E_FINITE] = 1.0 if finite else 0.0


# --------------------------------------------------------------------------- the Nash game


@njit(cache=True, error_model="numpy")
def step(net, lay, xn, work, fb, ib, max_iter, limit, has_start, eps, newton, newton_switch, newton_after):
    """The game at x_n, then a new solve from the pair held in the buffer (``has_start``: check it as a
    warm start; else, or with NEED_COLD, the caller puts the cold start in P and calls :func:`cold`).
    Returns the status; with a final one the gains are in the extra part."""
    _build(net, lay, xn, work, fb)
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    _begin(ist, fst, max_iter, limit, has_start, eps, newton, newton_switch, newton_after)
    if not has_start:
        ist[IST_STATUS] = NEED_COLD
        return NEED_COLD
    ist[IST_LYAP_CHECK] = 1 if fb[extra_offset(NZ) + E_QPD] == 1.0 else 0
    return _iterate(fb, ib)


@njit(cache=True, error_model="numpy")
def _iterate(fb, ib):
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    iterate(A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch)
    if ist[IST_STATUS] != RUNNING and ist[IST_STATUS] != NEED_COLD:
        _gains(fb, P[0], P[1])
    return ist[IST_STATUS]


@njit(cache=True, error_model="numpy")
def cold(fb, ib, max_iter, limit, eps, newton, newton_switch, newton_after):
    """A new solve from the cold start the caller put in P (the game of the last :func:`step`)."""
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    _begin(ist, fst, max_iter, limit, False, eps, newton, newton_switch, newton_after)
    return _iterate(fb, ib)


@njit(cache=True, error_model="numpy")
def resume(fb, ib):
    """Go on from the held state (after a deadline check); as :func:`step`."""
    return _iterate(fb, ib)


@njit(cache=True, error_model="numpy")
def finish(fb, ib):
    """A solve the caller stopped (deadline, max_iter): the held A_c's eigenvalues and the gains."""
    final_eig(fb, ib)
    P = _views(fb, ib)[3]
    _gains(fb, P[0], P[1])


# --------------------------------------------------------------------------- the joint Riccati equation


@njit(cache=True, error_model="numpy")
def _joint_views(fb, ib):
    e = extra_offset(NZ)
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    Sj = fb[e + E_SJ : e + E_SJ + NZ * NZ].reshape((NZ, NZ))
    return A, Sj, Q[0], P, iu, ju, table, ist, fst, fb[e + E_JW : e + E_JW + JOINT_WORK], fb[e + E_OUT : e + E_OUT + 2]


@njit(cache=True, error_model="numpy")
def joint_step(net, lay, xn, work, fb, ib, max_iter, limit, has_start, eps):
    """``sdre_coop``'s step: the game's A_z, S = S_u + S_a at x_n, then Kleinman's iteration from the P held in
    the buffer (``has_start``: check it stabilizes, else NEED_COLD and the caller puts the CARE's P there and
    calls :func:`joint_resume`). ``max_iter``: the solve's budget; ``limit``: iterations per call."""
    _build(net, lay, xn, work, fb)
    A, Sj, Q, P, iu, ju, table, ist, fst, jw, out = _joint_views(fb, ib)
    S = _views(fb, ib)[1]
    for i in range(NZ):
        for j in range(NZ):
            Sj[i, j] = S[0, i, j] + S[1, i, j]
    for i in range(ist.size):
        ist[i] = 0
    ist[IST_MAX_ITER], ist[IST_LIMIT], ist[IST_HAS_START] = max_iter, limit, 1 if has_start else 0
    fst[_kn.FST_EPS] = eps
    if not has_start:
        ist[IST_STATUS] = NEED_COLD
        return NEED_COLD
    if fb[extra_offset(NZ) + E_QPD] == 1.0:  # the first iteration tests the start (kleinman's check)
        ist[IST_LYAP_CHECK] = 1
        for i in range(NZ):
            for j in range(NZ):
                if not math.isfinite(P[0, i, j]):
                    ist[IST_STATUS] = NEED_COLD
                    return NEED_COLD
    elif not _kj.hurwitz_margin(A, Sj, P[0], jw) < 0.0:  # NaN (non-finite) fails
        ist[IST_STATUS] = NEED_COLD
        return NEED_COLD
    return joint_resume(fb, ib)


@njit(cache=True, error_model="numpy")
def joint_resume(fb, ib):
    """At most ``limit`` more iterations (the budget's rest). Returns CONVERGED, NON_FINITE, SINGULAR (the caller
    raises), MAX_ITER (the budget spent: with a per-call limit the caller checks its deadline first) or RUNNING;
    with CONVERGED, NON_FINITE or MAX_ITER the margin and the gains are in the buffer."""
    A, Sj, Q, P, iu, ju, table, ist, fst, jw, out = _joint_views(fb, ib)
    left = ist[IST_MAX_ITER] - ist[IST_ITERATIONS]
    check = ist[IST_LYAP_CHECK] != 0
    ist[IST_LYAP_CHECK] = 0
    code = _kj.kleinman(A, Sj, Q, P[0], table, iu, ju, jw, min(ist[IST_LIMIT], left), fst[_kn.FST_EPS], out, check)
    ist[IST_ITERATIONS] += int(out[0])
    if code == _kj.NOT_HURWITZ:
        ist[IST_STATUS] = NEED_COLD
    elif code == _kj.SINGULAR:
        ist[IST_STATUS] = SINGULAR
    elif code == _kj.NON_FINITE:
        ist[IST_STATUS] = NON_FINITE
    elif code == _kj.CONVERGED:
        ist[IST_STATUS] = CONVERGED
    elif ist[IST_ITERATIONS] >= ist[IST_MAX_ITER] and ist[IST_LIMIT] >= ist[IST_MAX_ITER]:
        ist[IST_STATUS] = MAX_ITER  # without a deadline (one call for the whole budget); else the caller decides
    else:
        ist[IST_STATUS] = RUNNING
    if ist[IST_STATUS] != RUNNING and ist[IST_STATUS] != SINGULAR and ist[IST_STATUS] != NEED_COLD:
        joint_finish(fb, ib)
    return ist[IST_STATUS]


@njit(cache=True, error_model="numpy")
def joint_finish(fb, ib):
    """The stopped solve's margin (max Re eig(A - S P)), P_a = P, and the gains."""
    A, Sj, Q, P, iu, ju, table, ist, fst, jw, out = _joint_views(fb, ib)
    fst[FST_MAX_REAL_EIG] = _kj.hurwitz_margin(A, Sj, P[0], jw)
    for i in range(NZ):
        for j in range(NZ):
            P[1, i, j] = P[0, i, j]
    _gains(fb, P[0], P[1])


# --------------------------------------------------------------------------- the command


@njit(cache=True, error_model="numpy")
def command(xn, Ku, Ka, x_e, u_e, dxi):
    """(u_e - K_u z, -K_a z) for z = [x_n - x_e; dxi]: the span-state design's inputs (elevator rad,
    throttle %, span rate 1/s) from the held gains (6 columns)."""
    z0 = xn[0] - x_e[0]
    z1 = xn[1] - x_e[1]
    z2 = xn[2] - x_e[2]
    z3 = xn[3] - x_e[3]
    z4 = xn[4] - x_e[4]
    out0 = u_e[0] - (Ku[0, 0] * z0 + Ku[0, 1] * z1 + Ku[0, 2] * z2 + Ku[0, 3] * z3 + Ku[0, 4] * z4 + Ku[0, 5] * dxi)
    out1 = u_e[1] - (Ku[1, 0] * z0 + Ku[1, 1] * z1 + Ku[1, 2] * z2 + Ku[1, 3] * z3 + Ku[1, 4] * z4 + Ku[1, 5] * dxi)
    v = -(Ka[0, 0] * z0 + Ka[0, 1] * z1 + Ka[0, 2] * z2 + Ka[0, 3] * z3 + Ka[0, 4] * z4 + Ka[0, 5] * dxi)
    return out0, out1, v
