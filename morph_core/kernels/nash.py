"""The Nash iterations of the coupled Riccati equations, compiled (the loop of ``nash.solve_nash``).

:mod:`autopilot.controllers.nash` documents the method: Lyapunov sweeps in the n(n+1)/2
symmetric unknowns (both players share one LU of the sweep's system), Newton on the
coupled equations once the sweeps have settled, a step kept only when it lowers the
residual and keeps A_c Hurwitz, the relative step test. :func:`iterate` runs the same
control flow on preallocated arrays; nothing is allocated per iteration.

What differs from the numpy path, at rounding level only:

- the small dense solves are Gaussian elimination with partial pivoting written out here
  (LAPACK's dgesv pivots the same way, but blocks its updates), singular when a pivot is
  exactly zero, as dgesv reports it;
- eigenvalues (the Hurwitz test and ``max_real_eig``) come from a Hessenberg reduction
  and Francis double-shift QR written out here (:func:`max_real_eig`), after scaling by
  powers of two (exact) as LAPACK's dgeev balances; numba's ``np.linalg.eigvals`` refuses
  real matrices whose eigenvalues are complex;
- matrix products are loops in index order instead of BLAS.

State between calls (so a wall-clock deadline can stop the loop between two iterates,
checked in Python): the pair P, its unknowns x, A_c and Y of the last iterate, and the
counters in ``ist``/``fst`` (``IST_*``/``FST_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ist: counters and settings (int64)
(
    IST_ITERATIONS,
    IST_NEWTON_STEPS,
    IST_REJECTED,
    IST_SWEEPS_SINCE_TRY,
    IST_WAIT,
    IST_TRY_NEWTON,
    IST_NEWTON,
    IST_STATUS,
    IST_MAX_ITER,
    IST_LIMIT,
    IST_PHASE,
    IST_HAS_START,
    IST_LYAP_CHECK,
) = range(13)
N_IST = 13
# fst: tolerances and results (float64)
FST_EPS, FST_SWITCH, FST_NEWTON_THRESHOLD, FST_STEP, FST_MAX_REAL_EIG = range(5)
N_FST = 5
# status
RUNNING, CONVERGED, MAX_ITER, NON_FINITE, DEADLINE, NEED_COLD, SINGULAR = range(7)
STATUS_NAMES = ("running", "converged", "max_iter", "non_finite", "deadline", "need_cold", "singular")
MAX_NEWTON_REJECTS = 4  # nash.MAX_NEWTON_REJECTS
_MAX_QR_ITERATIONS = 60  # per eigenvalue (LAPACK's dhseqr allows 30 per eigenvalue of a larger block)


# --------------------------------------------------------------------------- small dense algebra


@njit(cache=True, error_model="numpy")
def lu_solve(M, rhs):
    """Solve M X = rhs in place (rhs becomes X; M is destroyed) by Gaussian elimination with
    partial pivoting. False when a pivot is exactly zero (singular), as LAPACK's dgesv says."""
    n = M.shape[0]
    k_rhs = rhs.shape[1]
    for k in range(n):
        piv = k
        big = abs(M[k, k])
        for i in range(k + 1, n):
            v = abs(M[i, k])
            if v > big:
                big, piv = v, i
        if big == 0.0:
            return False
        if piv != k:
            for j in range(n):
                t = M[k, j]
                M[k, j] = M[piv, j]
                M[piv, j] = t
            for j in range(k_rhs):
                t = rhs[k, j]
                rhs[k, j] = rhs[piv, j]
                rhs[piv, j] = t
        inv = 1.0 / M[k, k]
        row_k = M[k]
        for i in range(k + 1, n):
            row_i = M[i]  # row views: the inner loop runs on contiguous memory
            f = row_i[k] * inv
            row_i[k] = f
            for j in range(k + 1, n):
                row_i[j] -= f * row_k[j]
            for j in range(k_rhs):
                rhs[i, j] -= f * rhs[k, j]
    for k in range(n - 1, -1, -1):
        for j in range(k_rhs):
            v = rhs[k, j]
            for i in range(k + 1, n):
                v -= M[k, i] * rhs[i, j]
            rhs[k, j] = v / M[k, k]
    return True


@njit(cache=True, error_model="numpy")
def _hessenberg(a, v):
    """Reduce a (n x n) to upper Hessenberg form in place by Householder reflections (similar to a)."""
    n = a.shape[0]
    for k in range(n - 2):
        norm = 0.0
        for i in range(k + 1, n):
            norm += a[i, k] * a[i, k]
        norm = math.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if a[k + 1, k] >= 0.0 else norm
        for i in range(k + 1, n):
            v[i] = a[i, k]
        v[k + 1] -= alpha
        vv = 0.0
        for i in range(k + 1, n):
            vv += v[i] * v[i]
        if vv == 0.0:
            continue
        for j in range(k, n):  # a <- (I - 2 v v^T / v^T v) a
            d = 0.0
            for i in range(k + 1, n):
                d += v[i] * a[i, j]
            d *= 2.0 / vv
            for i in range(k + 1, n):
                a[i, j] -= d * v[i]
        for i in range(n):  # a <- a (I - 2 v v^T / v^T v)
            d = 0.0
            for j in range(k + 1, n):
                d += a[i, j] * v[j]
            d *= 2.0 / vv
            for j in range(k + 1, n):
                a[i, j] -= d * v[j]
        for i in range(k + 2, n):
            a[i, k] = 0.0


@njit(cache=True, error_model="numpy")
def _balance(a):
    """Scale rows and columns by powers of two (exact) until their norms are close (dgebal's scaling)."""
    n = a.shape[0]
    done = False
    sweeps = 0
    while not done and sweeps < 100:
        done = True
        sweeps += 1
        for i in range(n):
            c = 0.0
            r = 0.0
            for j in range(n):
                if j != i:
                    c += abs(a[j, i])
                    r += abs(a[i, j])
            if c == 0.0 or r == 0.0:
                continue
            g = r / 2.0
            f = 1.0
            s = c + r
            while c < g:
                f *= 2.0
                c *= 4.0
            g = r * 2.0
            while c > g:
                f /= 2.0
                c /= 4.0
            if (c + r) / f < 0.95 * s:
                done = False
                for j in range(n):
                    a[i, j] /= f
                    a[j, i] *= f


@njit(cache=True, error_model="numpy")
def _hqr(a, wr, wi):
    """Eigenvalues of an upper Hessenberg matrix (destroyed) by the Francis double-shift QR
    iteration with deflation and exceptional shifts. False if it does not converge."""
    n = a.shape[0]
    anorm = 0.0
    for i in range(n):
        for j in range(max(i - 1, 0), n):
            anorm += abs(a[i, j])
    nn = n - 1
    t = 0.0
    while nn >= 0:
        its = 0
        while True:
            l = nn
            while l >= 1:  # a small subdiagonal element splits the matrix
                s = abs(a[l - 1, l - 1]) + abs(a[l, l])
                if s == 0.0:
                    s = anorm
                if abs(a[l, l - 1]) + s == s:
                    a[l, l - 1] = 0.0
                    break
                l -= 1
            x = a[nn, nn]
            if l == nn:  # one root
                wr[nn] = x + t
                wi[nn] = 0.0
                nn -= 1
                break
            y = a[nn - 1, nn - 1]
            w = a[nn, nn - 1] * a[nn - 1, nn]
            if l == nn - 1:  # two roots
                p = 0.5 * (y - x)
                q = p * p + w
                z = math.sqrt(abs(q))
                x += t
                if q >= 0.0:
                    z = p + (z if p >= 0.0 else -z)
                    wr[nn - 1] = wr[nn] = x + z
                    if z != 0.0:
                        wr[nn] = x - w / z
                    wi[nn - 1] = wi[nn] = 0.0
                else:
                    wr[nn - 1] = wr[nn] = x + p
                    wi[nn - 1] = -z
                    wi[nn] = z
                nn -= 2
                break
            if its >= _MAX_QR_ITERATIONS:
                return False
            if its == 10 or its == 20:  # exceptional shift
                t += x
                for i in range(nn + 1):
                    a[i, i] -= x
                s = abs(a[nn, nn - 1]) + abs(a[nn - 1, nn - 2])
                x = y = 0.75 * s
                w = -0.4375 * s * s
            its += 1
            m = nn - 2
            p = q = r = 0.0
            while m >= l:  # two small consecutive subdiagonal elements
                z = a[m, m]
                r = x - z
                s = y - z
                p = (r * s - w) / a[m + 1, m] + a[m, m + 1]
                q = a[m + 1, m + 1] - z - r - s
                r = a[m + 2, m + 1]
                s = abs(p) + abs(q) + abs(r)
                p /= s
                q /= s
                r /= s
                if m == l:
                    break
                u = abs(a[m, m - 1]) * (abs(q) + abs(r))
                v = abs(p) * (abs(a[m - 1, m - 1]) + abs(z) + abs(a[m + 1, m + 1]))
                if u + v == v:
                    break
                m -= 1
            for i in range(m + 2, nn + 1):
                a[i, i - 2] = 0.0
                if i != m + 2:
                    a[i, i - 3] = 0.0
            k = m
            while k <= nn - 1:  # the double QR step on rows l..nn, columns m..nn
                if k != m:
                    p = a[k, k - 1]
                    q = a[k + 1, k - 1]
                    r = a[k + 2, k - 1] if k != nn - 1 else 0.0
                    x = abs(p) + abs(q) + abs(r)
                    if x != 0.0:
                        p /= x
                        q /= x
                        r /= x
                s = math.sqrt(p * p + q * q + r * r)
                if p < 0.0:
                    s = -s
                if s != 0.0:
                    if k == m:
                        if l != m:
                            a[k, k - 1] = -a[k, k - 1]
                    else:
                        a[k, k - 1] = -s * x
                    p += s
                    x = p / s
                    y = q / s
                    z = r / s
                    q /= p
                    r /= p
                    for j in range(k, nn + 1):
                        p = a[k, j] + q * a[k + 1, j]
                        if k != nn - 1:
                            p += r * a[k + 2, j]
                            a[k + 2, j] -= p * z
                        a[k + 1, j] -= p * y
                        a[k, j] -= p * x
                    mmin = nn if nn < k + 3 else k + 3
                    for i in range(l, mmin + 1):
                        p = x * a[i, k] + y * a[i, k + 1]
                        if k != nn - 1:
                            p += z * a[i, k + 2]
                            a[i, k + 2] -= p * r
                        a[i, k + 1] -= p * q
                        a[i, k] -= p
                k += 1
            if l >= nn - 1:
                break
    return True


@njit(cache=True, error_model="numpy")
def eigenvalues(A, work, wr, wi):
    """Eigenvalues (wr + i wi) of A (n x n, left unchanged) into wr, wi; ``work``: (n + 1, n) scratch.
    False for a non-finite A or no convergence."""
    n = A.shape[0]
    a = work[:n]
    for i in range(n):
        for j in range(n):
            v = A[i, j]
            if not math.isfinite(v):
                return False
            a[i, j] = v
    _balance(a)
    _hessenberg(a, work[n])
    return _hqr(a, wr, wi)


@njit(cache=True, error_model="numpy")
def max_real_eig(A, work, wr, wi):
    """Largest real part of the eigenvalues of A (1/s); NaN for a non-finite A (as nash._max_real_eig)."""
    if not eigenvalues(A, work, wr, wi):
        return math.nan
    best = wr[0]
    for i in range(1, A.shape[0]):
        if wr[i] > best:
            best = wr[i]
    return best


@njit(cache=True, error_model="numpy")
def positive_definite(P, L):
    """P (n x n, symmetric) is positive definite: its Cholesky factorization (into ``L``) has positive pivots.
    False for a NaN anywhere."""
    n = P.shape[0]
    for j in range(n):
        d = P[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            v = P[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    return True


# --------------------------------------------------------------------------- the iteration's pieces


def lyapunov_table(n: int) -> np.ndarray:
    """(m, m, 5) int64: for equation r and unknown c of the map P -> A^T P + P A on the symmetric
    unknowns (unknown (i, j) stands for P_ij and P_ji, as nash._sym_maps), how many entries of A
    add up to its coefficient (0..4) and their flat indices."""
    iu, ju = np.triu_indices(n)
    m = iu.size
    table = np.zeros((m, m, 5), dtype=np.int64)
    for r, (k, h) in enumerate(zip(iu, ju)):
        for c, (i, j) in enumerate(zip(iu, ju)):
            idx = []
            for p, q in {(i, j), (j, i)}:
                if q == h:
                    idx.append(p * n + k)
                if p == k:
                    idx.append(q * n + h)
            table[r, c, 0] = len(idx)
            table[r, c, 1 : 1 + len(idx)] = sorted(idx)
    return table


@njit(cache=True, error_model="numpy")
def _neg_lyap(Ac, table, M, r0, c0, sign):
    """M[r0:r0+m, c0:c0+m] = sign * (-M(Ac)) (:func:`lyapunov_table`); solving -M(Ac) x = vech(Y)
    gives Ac^T P + P Ac = -Y."""
    m = table.shape[0]
    a = Ac.ravel()
    for r in range(m):
        for c in range(m):
            t = table[r, c]
            v = 0.0
            for q in range(t[0]):
                v += a[t[1 + q]]
            M[r0 + r, c0 + c] = -v * sign


@njit(cache=True, error_model="numpy")
def evaluate(A, S, Q, P, Ac, Y, tmp):
    """A_c = A - S_u P_u - S_a P_a and Y_l = P_l S_l P_l + Q_l (nash._evaluate); ``tmp``: (2, n, n)."""
    n = A.shape[0]
    for l in range(2):
        for i in range(n):
            for j in range(n):
                v = 0.0
                for k in range(n):
                    v += S[l, i, k] * P[l, k, j]
                tmp[l, i, j] = v
    for i in range(n):
        for j in range(n):
            Ac[i, j] = A[i, j] - tmp[0, i, j] - tmp[1, i, j]
    for l in range(2):
        for i in range(n):
            for j in range(n):
                v = 0.0
                for k in range(n):
                    v += P[l, i, k] * tmp[l, k, j]
                Y[l, i, j] = v + Q[l, i, j]


@njit(cache=True, error_model="numpy")
def _unvech(x, iu, ju, P):
    for c in range(iu.size):
        i, j = iu[c], ju[c]
        for l in range(2):
            P[l, i, j] = x[c, l]
            P[l, j, i] = x[c, l]


@njit(cache=True, error_model="numpy")
def _relative_step(x_new, x_old, iu, ju):
    du = da = pu = pa = 0.0
    for c in range(iu.size):
        fw = 1.0 if iu[c] == ju[c] else 2.0
        d0 = x_new[c, 0] - x_old[c, 0]
        d1 = x_new[c, 1] - x_old[c, 1]
        du += fw * d0 * d0
        da += fw * d1 * d1
        pu += fw * x_new[c, 0] * x_new[c, 0]
        pa += fw * x_new[c, 1] * x_new[c, 1]
    return math.sqrt(max(du / max(pu, 1.0), da / max(pa, 1.0)))


@njit(cache=True, error_model="numpy")
def _residual(P, Ac, Y, F):
    """F_l = sym(P_l A_c) + Y_l (nash._coupled_residual); returns sum of squares of both."""
    n = Ac.shape[0]
    total = 0.0
    for l in range(2):
        for i in range(n):
            for j in range(n):
                a = 0.0
                b = 0.0
                for k in range(n):
                    a += P[l, i, k] * Ac[k, j]
                    b += P[l, j, k] * Ac[k, i]
                v = a + b + Y[l, i, j]
                F[l, i, j] = v
                total += v * v
    return total


@njit(cache=True)
def scratch_size(n):
    m = n * (n + 1) // 2
    return (2 * m) * (2 * m) + m * m + 2 * m * 2 + m * 2 + 8 * n * n + n * n + (n + 1) * n + 2 * n


@njit(cache=True)
def float_offsets(n):
    """Offsets in the float buffer of: A, S (2, n, n), Q (2, n, n), P (2, n, n), x (m, 2), A_c, Y (2, n, n),
    the scratch, and its end (fst sits at 0)."""
    m = n * (n + 1) // 2
    o_a = N_FST
    o_s = o_a + n * n
    o_q = o_s + 2 * n * n
    o_p = o_q + 2 * n * n
    o_x = o_p + 2 * n * n
    o_ac = o_x + 2 * m
    o_y = o_ac + n * n
    o_scr = o_y + 2 * n * n
    return o_a, o_s, o_q, o_p, o_x, o_ac, o_y, o_scr, o_scr + scratch_size(n)


@njit(cache=True)
def extra_offset(n):
    """Where the caller's part of the float buffer starts."""
    return float_offsets(n)[8]


# int buffer: n, ist, iu, ju, the Lyapunov table
I_N = 0
I_IST = 1


def int_size(n: int) -> int:
    m = n * (n + 1) // 2
    return I_IST + N_IST + 2 * m + 5 * m * m


class Buffers:
    """The two arrays of one problem size (n states) that :func:`run` works on, and named views of them.

    Two arrays, because each array argument is what a call from Python costs here (about
    0.3 us each on a busy machine: thirteen separate ones took more than the solve).
    ``extra`` floats after the solver's own part (:attr:`extra`) are the caller's."""

    def __init__(self, n: int, extra: int = 0):
        iu, ju = np.triu_indices(n)
        m = iu.size
        self.n, self.m = n, m
        o_a, o_s, o_q, o_p, o_x, o_ac, o_y, o_scr, end = float_offsets(n)
        self.fb = np.zeros(end + extra)
        self.extra = self.fb[end:]
        self.ib = np.zeros(int_size(n), dtype=np.int64)
        self.ib[I_N] = n
        o_iu = I_IST + N_IST
        self.ib[o_iu : o_iu + m] = iu
        self.ib[o_iu + m : o_iu + 2 * m] = ju
        self.ib[o_iu + 2 * m :] = lyapunov_table(n).ravel()
        fb = self.fb
        self.fst = fb[:N_FST]
        self.A = fb[o_a:o_s].reshape(n, n)
        self.S = fb[o_s:o_q].reshape(2, n, n)
        self.Q = fb[o_q:o_p].reshape(2, n, n)
        self.P = fb[o_p:o_x].reshape(2, n, n)
        self.x = fb[o_x:o_ac].reshape(m, 2)
        self.Ac = fb[o_ac:o_y].reshape(n, n)
        self.Y = fb[o_y:o_scr].reshape(2, n, n)
        self.ist = self.ib[I_IST : I_IST + N_IST]

    def run(self) -> None:
        run(self.fb, self.ib)

    def final_eig(self) -> float:
        """fst[FST_MAX_REAL_EIG] for the held A_c (a solve the caller stopped: deadline, max_iter)."""
        return final_eig(self.fb, self.ib)


@njit(cache=True, error_model="numpy")
def _views(fb, ib):
    n = ib[I_N]
    m = n * (n + 1) // 2
    o_a, o_s, o_q, o_p, o_x, o_ac, o_y, o_scr, end = float_offsets(n)
    o_iu = I_IST + N_IST
    return (  # A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch
        fb[o_a:o_s].reshape((n, n)),
        fb[o_s:o_q].reshape((2, n, n)),
        fb[o_q:o_p].reshape((2, n, n)),
        fb[o_p:o_x].reshape((2, n, n)),
        fb[o_x:o_ac].reshape((m, 2)),
        fb[o_ac:o_y].reshape((n, n)),
        fb[o_y:o_scr].reshape((2, n, n)),
        ib[o_iu : o_iu + m],
        ib[o_iu + m : o_iu + 2 * m],
        ib[o_iu + 2 * m : o_iu + 2 * m + 5 * m * m].reshape((m, m, 5)),
        ib[I_IST : I_IST + N_IST],
        fb[:N_FST],
        fb[o_scr:end],
    )


@njit(cache=True, error_model="numpy")
def run(fb, ib):
    """:func:`iterate` on the two buffers of :class:`Buffers`."""
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    iterate(A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch)


@njit(cache=True, error_model="numpy")
def final_eig(fb, ib):
    A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch = _views(fb, ib)
    n = A.shape[0]
    at = scratch.size - (n + 1) * n - 2 * n
    fst[FST_MAX_REAL_EIG] = max_real_eig(
        Ac,
        scratch[at : at + (n + 1) * n].reshape((n + 1, n)),
        scratch[at + (n + 1) * n : at + (n + 1) * n + n],
        scratch[scratch.size - n :],
    )
    return fst[FST_MAX_REAL_EIG]


@njit(cache=True, error_model="numpy")
def iterate(A, S, Q, P, x, Ac, Y, iu, ju, table, ist, fst, scratch):
    """Run the solve from its state in ``ist``/``fst``.

    Phase 0 (a new solve): with a start pair (ist[IST_HAS_START]), check it (finite, A_c
    Hurwitz) or stop with NEED_COLD; without one, P is the cold start (the auxiliary CAREs,
    solved by the caller). With ist[IST_LYAP_CHECK] (the caller's promise that Q_u and Q_a are
    positive definite) the Hurwitz test is the first sweep's own: its Lyapunov equation
    A_c^T P + P A_c = -Y has Y_l = P_l S_l P_l + Q_l > 0, so (Lyapunov's theorem) A_c is Hurwitz
    exactly when the solution is unique and positive definite for both players. The sweep is the
    one the iteration takes next anyway, so this costs two 6 x 6 Cholesky tests instead of an
    eigenvalue problem; a start that fails it stops with NEED_COLD as the eigenvalue test's would.
    Phase 1: sweeps and Newton steps as nash.solve_nash, until
    converged, non-finite, max_iter, SINGULAR (a sweep's system; the caller raises), or
    ist[IST_LIMIT] iterations in this call: then it returns with status RUNNING, even at
    max_iter, and the caller decides (its deadline first, then max_iter, as solve_nash
    checks them). With a final status fst[FST_MAX_REAL_EIG] holds the last iterate's largest
    real eigenvalue part.
    """
    n = A.shape[0]
    m = iu.size
    at = 0
    J = scratch[at : at + 4 * m * m].reshape((2 * m, 2 * m))  # the Newton system
    at += 4 * m * m
    M = scratch[at : at + m * m].reshape((m, m))  # the sweep's system
    at += m * m
    rhs = scratch[at : at + 4 * m].reshape((2 * m, 2))
    at += 4 * m
    xn = scratch[at : at + 2 * m].reshape((m, 2))  # the candidate's unknowns
    at += 2 * m
    F = scratch[at : at + 2 * n * n].reshape((2, n, n))
    at += 2 * n * n
    tmp = scratch[at : at + 2 * n * n].reshape((2, n, n))
    at += 2 * n * n
    Pn = scratch[at : at + 2 * n * n].reshape((2, n, n))
    at += 2 * n * n
    Yn = scratch[at : at + 2 * n * n].reshape((2, n, n))
    at += 2 * n * n
    Acn = scratch[at : at + n * n].reshape((n, n))
    at += n * n
    ew = scratch[at : at + (n + 1) * n].reshape((n + 1, n))  # eigenvalue work
    at += (n + 1) * n
    wr = scratch[at : at + n]
    wi = scratch[at + n : at + 2 * n]
    rhs1 = rhs[:m]

    unchecked = False  # the start's Hurwitz test is the first sweep's (IST_LYAP_CHECK)
    if ist[IST_PHASE] == 0:
        if ist[IST_HAS_START]:
            for l in range(2):
                for i in range(n):
                    for j in range(n):
                        if not math.isfinite(P[l, i, j]):
                            ist[IST_STATUS] = NEED_COLD
                            return
            evaluate(A, S, Q, P, Ac, Y, tmp)
            if not ist[IST_LYAP_CHECK] and not max_real_eig(Ac, ew, wr, wi) < 0.0:
                ist[IST_STATUS] = NEED_COLD
                return
            unchecked = ist[IST_LYAP_CHECK] != 0
        else:
            evaluate(A, S, Q, P, Ac, Y, tmp)
        for c in range(m):
            for l in range(2):
                x[c, l] = P[l, iu[c], ju[c]]
        ist[IST_PHASE] = 1
        ist[IST_STATUS] = RUNNING

    eps = fst[FST_EPS]
    done = 0
    while ist[IST_ITERATIONS] < ist[IST_MAX_ITER]:
        kind_newton = False
        step = 0.0
        if ist[IST_TRY_NEWTON]:
            ist[IST_SWEEPS_SINCE_TRY] = 0
            accepted = False
            res0 = _residual(P, Ac, Y, F)
            # -J d = vech(F): diagonal blocks -M(A_c), off-diagonal M(S_a P_u), M(S_u P_a)
            for i in range(n):
                for j in range(n):
                    a0 = 0.0
                    a1 = 0.0
                    for k in range(n):
                        a0 += S[1, i, k] * P[0, k, j]
                        a1 += S[0, i, k] * P[1, k, j]
                    tmp[0, i, j] = a0
                    tmp[1, i, j] = a1
            _neg_lyap(Ac, table, J, 0, 0, 1.0)
            _neg_lyap(Ac, table, J, m, m, 1.0)
            _neg_lyap(tmp[0], table, J, 0, m, -1.0)
            _neg_lyap(tmp[1], table, J, m, 0, -1.0)
            for c in range(m):
                rhs[c, 0] = F[0, iu[c], ju[c]]
                rhs[m + c, 0] = F[1, iu[c], ju[c]]
            if lu_solve(J, rhs[:, 0:1]):
                for c in range(m):
                    xn[c, 0] = x[c, 0] + rhs[c, 0]
                    xn[c, 1] = x[c, 1] + rhs[m + c, 0]
                nstep = _relative_step(xn, x, iu, ju)
                if math.isfinite(nstep):
                    _unvech(xn, iu, ju, Pn)
                    evaluate(A, S, Q, Pn, Acn, Yn, tmp)
                    keep = True
                    if nstep > eps:  # below eps a step is kept unchecked (nash._newton_iterate)
                        keep = _residual(Pn, Acn, Yn, F) < res0 and max_real_eig(Acn, ew, wr, wi) < 0.0
                    if keep:
                        for l in range(2):
                            for i in range(n):
                                for j in range(n):
                                    P[l, i, j] = Pn[l, i, j]
                                    Y[l, i, j] = Yn[l, i, j]
                        for i in range(n):
                            for j in range(n):
                                Ac[i, j] = Acn[i, j]
                        for c in range(m):
                            x[c, 0] = xn[c, 0]
                            x[c, 1] = xn[c, 1]
                        step = nstep
                        accepted = True
            if accepted:
                kind_newton = True
                ist[IST_NEWTON_STEPS] += 1
            else:
                ist[IST_REJECTED] += 1
                fst[FST_SWITCH] *= 0.1
                ist[IST_WAIT] *= 2
                ist[IST_NEWTON] = 1 if ist[IST_REJECTED] < MAX_NEWTON_REJECTS else 0
        if not kind_newton:
            _neg_lyap(Ac, table, M, 0, 0, 1.0)
            for c in range(m):
                rhs1[c, 0] = Y[0, iu[c], ju[c]]
                rhs1[c, 1] = Y[1, iu[c], ju[c]]
            if not lu_solve(M, rhs1):
                ist[IST_STATUS] = NEED_COLD if unchecked else SINGULAR  # singular: A_c is not Hurwitz
                return
            for c in range(m):
                xn[c, 0] = rhs1[c, 0]
                xn[c, 1] = rhs1[c, 1]
            if unchecked:
                unchecked = False
                _unvech(xn, iu, ju, Pn)
                if not (positive_definite(Pn[0], tmp[0]) and positive_definite(Pn[1], tmp[1])):
                    ist[IST_STATUS] = NEED_COLD
                    return
            _unvech(xn, iu, ju, P)
            evaluate(A, S, Q, P, Ac, Y, tmp)
            step = _relative_step(xn, x, iu, ju)
            for c in range(m):
                x[c, 0] = xn[c, 0]
                x[c, 1] = xn[c, 1]
            ist[IST_SWEEPS_SINCE_TRY] += 1
        ist[IST_ITERATIONS] += 1
        fst[FST_STEP] = step
        if not math.isfinite(step):
            ist[IST_STATUS] = NON_FINITE
            break
        if step <= eps:
            ist[IST_STATUS] = CONVERGED
            break
        if kind_newton:
            ist[IST_TRY_NEWTON] = 1 if (ist[IST_NEWTON] and step > fst[FST_NEWTON_THRESHOLD]) else 0
        else:
            ist[IST_TRY_NEWTON] = (
                1 if (ist[IST_NEWTON] and (step < fst[FST_SWITCH] or ist[IST_SWEEPS_SINCE_TRY] >= ist[IST_WAIT])) else 0
            )
        done += 1
        if done >= ist[IST_LIMIT]:
            return  # paused, RUNNING: the caller checks its deadline (and max_iter) and goes on
    if ist[IST_STATUS] == RUNNING:
        ist[IST_STATUS] = MAX_ITER
    fst[FST_MAX_REAL_EIG] = max_real_eig(Ac, ew, wr, wi)
