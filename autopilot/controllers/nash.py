"""Nash pair of the morphing game: the coupled SDREs (paper eqs. A1-A2) at one state.

At a frozen state the game of Section IV is a two-player linear-quadratic game

    x' = A x + B_u u + B_a a,
    J_u = 1/2 int x'Q_u x + u'R_u u,    J_a = 1/2 int x'Q_a x + a'R_a a,

whose feedback Nash pair (P_u, P_a) solves, with S_l = B_l R_l^-1 B_l^T and
A_c = A - S_u P_u - S_a P_a,

    A1:  sym(P_u (A - S_a P_a)) - P_u S_u P_u + Q_u = 0
    A2:  sym(P_a (A - S_u P_u)) - P_a S_a P_a + Q_a = 0,      sym(X) = X + X^T,

or equivalently F_l = sym(P_l A_c) + P_l S_l P_l + Q_l = 0 (the form the
iterations use).

A morphing player with an objective of its own (``Rau``, the two-objective game) also pays for the flight
player's inputs, J_a = 1/2 int x'Q_a x + a'R_a a + u'R_au u; with u = -K_u x that is x'(K_u' R_au K_u)x, so
A2 gains the term P_u S_own P_u, S_own = B_u R_u^-1 R_au R_u^-1 B_u^T, and player a's Y_l with it (the
flight player's A1 is unchanged). The stabilizing pair makes A_c Hurwitz; then P_l >= 0 follows
from the Lyapunov form, so no separate definiteness test is needed.

Solver (Algorithm 2 with Algorithm 3's stopping rules):

- start: the auxiliary CAREs A3 (player u alone) and A4 (player a against
  u's gain), or a warm pair that still makes A_c Hurwitz;
- Lyapunov sweeps A5/C33: both players' Lyapunov equations share A_c, so one
  LU factorization of the n(n+1)/2 system serves both right-hand sides;
- Newton on A1-A2 once the sweeps have settled: the sweep is Newton with the
  cross-coupling blocks dropped, so adding them back costs one 2x larger
  solve and turns linear convergence into quadratic. Plain Newton from the
  cold start can leave the stabilizing branch, so Newton is tried only once
  the relative sweep step is below ``newton_switch`` (1e-2) or after
  ``newton_after`` (4) sweeps, and a step is kept only if it lowers
  ||F_u||^2 + ||F_a||^2 and keeps A_c Hurwitz. A rejected step is replaced by
  a sweep; the next try waits for 10x smaller steps or twice as many sweeps,
  and after MAX_NEWTON_REJECTS rejections the solve finishes with sweeps.

Norms: every matrix norm here is the Frobenius norm. Convergence (Algorithm 3
step 4, made relative so it does not depend on the units of Q):
||P_l^(i+1) - P_l^(i)|| <= eps * max(1, ||P_l^(i+1)||) for both players.

Speed: numpy's cost is per call, not per flop, at n = 5, so the hot loop works
on stacked (2, n, n) arrays (one call for both players) and calls LAPACK's
dgesv/dgeev directly (3-6 us instead of 10-20 us through numpy.linalg).
Run the control process with one BLAS thread (DESIGN section 6).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import InitVar, dataclass, field
from functools import cached_property, lru_cache

import numpy as np
from scipy.linalg import lapack, solve_continuous_are

from morph_core import kernels
from morph_core.errors import MorphError

# Relative tolerance of the symmetry test on Q and R: loose enough for weights
# assembled by floating-point products, tight enough to catch a transposed block.
SYM_RTOL = 1e-9
# Q >= 0 test: smallest eigenvalue >= -PSD_RTOL * largest |eigenvalue|.
PSD_RTOL = 1e-10
DEFAULT_EPS = 1e-9
DEFAULT_MAX_ITER = 100
# Relative sweep step below which Newton is tried (see module docstring).
DEFAULT_NEWTON_SWITCH = 1e-2
# ... or after this many sweeps, whatever their step (slowly contracting sweeps).
DEFAULT_NEWTON_AFTER = 4
# After this many rejected Newton steps a solve continues with sweeps only.
MAX_NEWTON_REJECTS = 4

_dgesv = lapack.dgesv
_dgeev = lapack.dgeev


class NashInputError(MorphError):
    """The game's matrices have the wrong shape or violate Q >= 0, R > 0, symmetry or finiteness."""


class NashSolveError(MorphError):
    """The coupled equations could not be worked on (a CARE failed, a Lyapunov system is singular)."""


# --------------------------------------------------------------------------- symmetric unknowns


@dataclass(frozen=True, eq=False)
class _SymMaps:
    """Index maps between a symmetric n x n matrix and its m = n(n+1)/2 upper-triangle unknowns.

    ``neg_lyap_map`` is the linear map vec(A_c) -> vec(-M), M the matrix of
    P -> A_c^T P + P A_c on the unknowns, so building the system is one gemv.
    ``frob_weights`` (1 on the diagonal, 2 off it) turn sums over the unknowns
    into squared Frobenius norms of the full matrices.
    """

    n: int
    m: int
    vech_idx: np.ndarray  # (m,) flat indices of the upper triangle, row by row
    full_idx: np.ndarray  # (n, n) index into the unknowns of each entry
    neg_lyap_map: np.ndarray  # (m*m, n*n)
    frob_weights: np.ndarray  # (m,)


@lru_cache(maxsize=16)
def _sym_maps(n: int) -> _SymMaps:
    iu, ju = np.triu_indices(n)
    m = iu.size
    full_idx = np.empty((n, n), dtype=np.intp)
    full_idx[iu, ju] = np.arange(m)
    full_idx[ju, iu] = np.arange(m)
    # (A^T P + P A)_kh = sum_p A_pk P_ph + sum_q P_kq A_qh; unknown P_ij sits at (i, j) and (j, i).
    G = np.zeros((m, m, n, n))
    for r, (k, h) in enumerate(zip(iu, ju)):
        for c, (i, j) in enumerate(zip(iu, ju)):
            for p, q in {(i, j), (j, i)}:
                if q == h:
                    G[r, c, p, k] -= 1.0
                if p == k:
                    G[r, c, q, h] -= 1.0
    maps = _SymMaps(n, m, iu * n + ju, full_idx, G.reshape(m * m, n * n), np.where(iu == ju, 1.0, 2.0))
    for a in (maps.vech_idx, maps.full_idx, maps.neg_lyap_map, maps.frob_weights):
        a.setflags(write=False)
    return maps


def _neg_lyap_matrix(maps: _SymMaps, Ac: np.ndarray) -> np.ndarray:
    """-M(A_c): solving -M x = vech(Y) gives A_c^T P + P A_c = -Y."""
    return (maps.neg_lyap_map @ Ac.reshape(-1)).reshape(maps.m, maps.m)


def _vech(maps: _SymMaps, X: np.ndarray) -> np.ndarray:
    """(k, n, n) symmetric stack -> (m, k) unknowns (upper triangles, one column per matrix)."""
    return X.reshape(X.shape[0], -1)[:, maps.vech_idx].T


def _unvech(maps: _SymMaps, x: np.ndarray) -> np.ndarray:
    """(m, k) unknowns -> (k, n, n) symmetric stack."""
    return x.T[:, maps.full_idx]


def _relative_step(maps: _SymMaps, x_new: np.ndarray, x_old: np.ndarray) -> float:
    """max_l ||dP_l|| / max(1, ||P_l||), Frobenius, from the unknowns (Algorithm 3 step 4, relative)."""
    du, da, pu, pa = (maps.frob_weights @ np.square(np.concatenate((x_new - x_old, x_new), axis=1))).tolist()
    return math.sqrt(max(du / max(pu, 1.0), da / max(pa, 1.0)))


def _solve(M: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """LAPACK dgesv: one LU of M for all columns of rhs."""
    x, info = _dgesv(M, rhs)[2:]
    if info != 0:
        raise NashSolveError(
            f"singular linear system (dgesv info {info}): A_c has eigenvalues "
            "summing to zero, so the Lyapunov equation has no unique solution"
        )
    return x


def _max_real_eig(Ac: np.ndarray) -> float:
    """Largest real part of the eigenvalues (1/s); NaN for a non-finite matrix."""
    if not np.isfinite(Ac).all():
        return float("nan")
    wr, _, _, _, info = _dgeev(Ac, compute_vl=0, compute_vr=0)
    return float(wr.max()) if info == 0 else float("nan")


def lyapunov_sym(Ac: np.ndarray, Y) -> np.ndarray:
    """Solve Ac^T P_k + P_k Ac = -Y_k for symmetric P_k, all k with one LU factorization.

    ``Y`` is one symmetric n x n matrix or a stack/list of them (only their upper
    triangles are read). Returns P with the same leading shape as ``Y``. Working
    in the n(n+1)/2 symmetric unknowns instead of scipy's Bartels-Stewart keeps
    the cost at one small dense solve, and the factorization is shared by every
    right-hand side. Raises NashSolveError when the system is singular.
    """
    Ac = np.asarray(Ac, dtype=float)
    Y = np.asarray(Y, dtype=float)
    n = Ac.shape[0] if Ac.ndim == 2 else 0
    if n == 0 or Ac.shape != (n, n) or Y.ndim not in (2, 3) or Y.shape[-2:] != (n, n):
        raise NashInputError(f"lyapunov_sym: Ac must be n x n and Y n x n or k x n x n, got {Ac.shape} and {Y.shape}")
    maps = _sym_maps(n)
    P = _unvech(maps, _solve(_neg_lyap_matrix(maps, Ac), _vech(maps, Y.reshape(-1, n, n))))
    return P[0] if Y.ndim == 2 else P


# --------------------------------------------------------------------------- the problem


def _as_matrix(name: str, X, shape: tuple[int, int]) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.shape != shape:
        raise NashInputError(f"{name} must be {shape[0]} x {shape[1]}, got shape {X.shape}")
    return X


def _diagonal_or_none(X: np.ndarray) -> np.ndarray | None:
    """The diagonal of X if X is diagonal, else None (the fast paths for diagonal weights)."""
    d = np.diagonal(X)
    return d.copy() if np.count_nonzero(X) == np.count_nonzero(d) else None


def _as_weight(name: str, R, m: int) -> tuple[np.ndarray, np.ndarray | None]:
    """R as an m x m matrix plus its diagonal when R is diagonal (a 1-D R means diag(R))."""
    R = np.asarray(R, dtype=float)
    if R.shape == (m,):
        return np.diag(R), R
    if R.shape != (m, m):
        raise NashInputError(f"{name} must be {m} x {m} (or its diagonal, length {m}), got shape {R.shape}")
    return R, _diagonal_or_none(R)


def _check_symmetric(name: str, X: np.ndarray) -> None:
    scale = np.abs(X).max()
    if np.abs(X - X.T).max() > SYM_RTOL * scale:
        raise NashInputError(
            f"{name} is not symmetric (max |{name} - {name}^T| = "
            f"{np.abs(X - X.T).max():.3g}, max |{name}| = {scale:.3g})"
        )


def _check_psd(name: str, Q: np.ndarray, diag: np.ndarray | None) -> None:
    w = diag if diag is not None else np.linalg.eigvalsh(Q)
    if w.min() < -PSD_RTOL * max(np.abs(w).max(), np.finfo(float).tiny):
        raise NashInputError(f"{name} must be positive semidefinite; smallest eigenvalue {w.min():.3g}")


def _check_pd(name: str, R: np.ndarray, diag: np.ndarray | None) -> None:
    if diag is not None:
        ok = bool((diag > 0).all())
    else:
        try:
            np.linalg.cholesky(R)
            ok = True
        except np.linalg.LinAlgError:
            ok = False
    if not ok:
        raise NashInputError(f"{name} must be positive definite (Cholesky failed or a diagonal entry <= 0)")


def _inverse_times_transpose(R: np.ndarray, diag: np.ndarray | None, B: np.ndarray) -> np.ndarray:
    """R^-1 B^T, by a division when R is diagonal (R_a may be 25 x 25)."""
    if diag is not None:
        return B.T / diag[:, None]
    return np.linalg.solve(R, B.T)


@dataclass(frozen=True, eq=False)
class GameProblem:
    """The frozen-state game (A, B_u, B_a, Q_u, Q_a, R_u, R_a); SI units of the state and inputs.

    Shapes: A n x n, B_u n x m_u, B_a n x m_a, Q_u, Q_a n x n, R_u m_u x m_u,
    R_a m_a x m_a (a 1-D R is read as its diagonal; a diagonal R, given either
    way, takes a division instead of a solve).

    Shapes are always checked (a wrong shape would otherwise surface as an
    obscure broadcasting error deep in the solver). ``check=True`` (default)
    also checks finiteness, symmetry of Q and R (relative tolerance SYM_RTOL;
    they are then symmetrized), Q >= 0 (eigvalsh, or the diagonal) and R > 0
    (Cholesky, or the diagonal): ~25 us on top of the ~20 us of construction
    at n = 5 with a 25 x 25 R_a (one BLAS thread). The online controller,
    which builds its weights once, may pass ``check=False`` and skip them;
    non-finite entries then come out as an unusable solution, not an error.

    Derived once per problem: S_u = B_u R_u^-1 B_u^T, S_a = B_a R_a^-1 B_a^T and
    the gain maps R_l^-1 B_l^T.
    """

    A: np.ndarray
    Bu: np.ndarray
    Ba: np.ndarray
    Qu: np.ndarray
    Qa: np.ndarray
    Ru: np.ndarray
    Ra: np.ndarray
    check: InitVar[bool] = True
    Rau: np.ndarray | None = None  # m_u x m_u: the morphing player's own weight on u
    S: np.ndarray = field(init=False, repr=False)  # (2, n, n): S_u, S_a
    S_cross: np.ndarray = field(init=False, repr=False)  # (2, n, n): S_a, S_u (Newton's coupling)
    Q: np.ndarray = field(init=False, repr=False)  # (2, n, n): Q_u, Q_a
    gain_u: np.ndarray = field(init=False, repr=False)  # R_u^-1 B_u^T, m_u x n
    gain_a: np.ndarray = field(init=False, repr=False)  # R_a^-1 B_a^T, m_a x n
    S_own: np.ndarray | None = field(init=False, repr=False)  # gain_u^T R_au gain_u (None without Rau)
    _diag: tuple = field(init=False, repr=False)  # diagonals of R_u, R_a (None: full)

    def __post_init__(self, check: bool) -> None:
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
            raise NashInputError(f"A must be square n x n, got shape {A.shape}")
        n = A.shape[0]
        Bu = np.asarray(self.Bu, dtype=float)
        Ba = np.asarray(self.Ba, dtype=float)
        for name, B in (("Bu", Bu), ("Ba", Ba)):
            if B.ndim != 2 or B.shape[0] != n or B.shape[1] == 0:
                raise NashInputError(f"{name} must be {n} x m with m >= 1 (A is {n} x {n}), got shape {B.shape}")
        Qu = _as_matrix("Qu", self.Qu, (n, n))
        Qa = _as_matrix("Qa", self.Qa, (n, n))
        Ru, du = _as_weight("Ru", self.Ru, Bu.shape[1])
        Ra, da = _as_weight("Ra", self.Ra, Ba.shape[1])
        if check:
            Qu, Qa, Ru, Ra = self._checked_values(A, Bu, Ba, Qu, Qa, Ru, Ra, du, da)
        Rau = None
        if self.Rau is not None:
            Rau = _as_matrix("Rau", np.diag(self.Rau) if np.ndim(self.Rau) == 1 else self.Rau, (Bu.shape[1],) * 2)
            if not np.isfinite(Rau).all():
                raise NashInputError("Rau has non-finite entries (NaN or inf)")
            _check_symmetric("Rau", Rau)
            _check_psd("Rau", Rau, _diagonal_or_none(Rau))
        for name, value in (
            ("Qu", Qu),
            ("Qa", Qa),
            ("Ru", Ru),
            ("Ra", Ra),
            ("Q", np.stack((Qu, Qa))),
            ("_diag", (du, da)),
            ("Rau", Rau),
        ):
            object.__setattr__(self, name, value)
        self._set_dynamics(A, Bu, Ba)

    def _set_dynamics(self, A: np.ndarray, Bu: np.ndarray, Ba: np.ndarray) -> None:
        du, da = self._diag
        gain_u = _inverse_times_transpose(self.Ru, du, Bu)
        gain_a = _inverse_times_transpose(self.Ra, da, Ba)
        S = np.stack((Bu @ gain_u, Ba @ gain_a))
        S = 0.5 * (S + S.transpose(0, 2, 1))
        S_own = None if self.Rau is None else gain_u.T @ self.Rau @ gain_u
        for name, value in (
            ("A", A),
            ("Bu", Bu),
            ("Ba", Ba),
            ("S", S),
            ("S_cross", S[::-1].copy()),
            ("gain_u", gain_u),
            ("gain_a", gain_a),
            ("S_own", S_own),
        ):
            object.__setattr__(self, name, value)

    def with_dynamics(self, A: np.ndarray, Bu: np.ndarray, Ba: np.ndarray) -> GameProblem:
        """The same weights (already converted and checked) with new A, B_u, B_a of the same
        shapes: what a control step needs, without re-reading four constant matrices."""
        A, Bu, Ba = (np.asarray(M, dtype=float) for M in (A, Bu, Ba))
        if A.shape != self.A.shape or Bu.shape != self.Bu.shape or Ba.shape != self.Ba.shape:
            raise NashInputError(
                f"with_dynamics needs shapes {self.A.shape}, {self.Bu.shape}, {self.Ba.shape}, "
                f"got {A.shape}, {Bu.shape}, {Ba.shape}"
            )
        new = object.__new__(GameProblem)
        for name in ("Qu", "Qa", "Ru", "Ra", "Q", "_diag", "Rau"):
            object.__setattr__(new, name, getattr(self, name))
        new._set_dynamics(A, Bu, Ba)
        return new

    @staticmethod
    def _checked_values(A, Bu, Ba, Qu, Qa, Ru, Ra, du, da):
        for name, X in (("A", A), ("Bu", Bu), ("Ba", Ba), ("Qu", Qu), ("Qa", Qa), ("Ru", Ru), ("Ra", Ra)):
            if not np.isfinite(X).all():
                raise NashInputError(f"{name} has non-finite entries (NaN or inf)")
        out = []
        for name, X, diag in (
            ("Qu", Qu, _diagonal_or_none(Qu)),
            ("Qa", Qa, _diagonal_or_none(Qa)),
            ("Ru", Ru, du),
            ("Ra", Ra, da),
        ):
            if diag is None:
                _check_symmetric(name, X)
                X = 0.5 * (X + X.T)
            (_check_psd if name.startswith("Q") else _check_pd)(name, X, diag)
            out.append(X)
        return tuple(out)

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def Su(self) -> np.ndarray:
        return self.S[0]

    @property
    def Sa(self) -> np.ndarray:
        return self.S[1]

    def closed_loop(self, Pu: np.ndarray, Pa: np.ndarray) -> np.ndarray:
        """A_c = A - S_u P_u - S_a P_a (eq. C15)."""
        return self.A - self.S[0] @ Pu - self.S[1] @ Pa


# --------------------------------------------------------------------------- residuals and start


def coupled_residuals(problem: GameProblem, Pu: np.ndarray, Pa: np.ndarray) -> tuple[float, float]:
    """Relative residuals of A1 and A2 in the paper's form.

    For player l against the other player's P: res_l = ||sym(P_l A_-l) - P_l S_l P_l + Q_l||
    / (||sym(P_l A_-l)|| + ||P_l S_l P_l|| + ||Q_l||), Frobenius norms, with
    A_-u = A - S_a P_a and A_-a = A - S_u P_u: the residual measured against
    the size of the terms that must cancel (the bare norm when all of them
    are 0; NaN when P is not finite).
    """
    P = np.stack((np.asarray(Pu, dtype=float), np.asarray(Pa, dtype=float)))
    Ac, Y = _evaluate(problem, P)
    return _relative_residuals(problem, P, Ac, Y)


def _relative_residuals(problem: GameProblem, P: np.ndarray, Ac: np.ndarray, Y: np.ndarray) -> tuple[float, float]:
    """coupled_residuals from the iterate's A_c and Y: sym(P_l A_-l) = sym(P_l A_c) + 2 P_l S_l P_l."""
    PA = P @ Ac
    sym_c = PA + PA.transpose(0, 2, 1)
    PSP = Y - problem.Q
    terms = np.stack((sym_c + Y, sym_c + 2.0 * PSP, PSP, problem.Q))
    (ru, ra), (su, sa), (pu, pa), (qu, qa) = np.sqrt(np.square(terms).sum(axis=(2, 3))).tolist()
    scale_u, scale_a = su + pu + qu, sa + pa + qa
    return (ru / scale_u if scale_u > 0 else ru), (ra / scale_a if scale_a > 0 else ra)


def _care(A, B, Q, R, label: str) -> np.ndarray:
    try:
        P = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NashSolveError(f"auxiliary SDRE {label} has no stabilizing solution: {exc}") from exc
    if not np.isfinite(P).all():
        raise NashSolveError(f"auxiliary SDRE {label} returned non-finite entries")
    return 0.5 * (P + P.T)


def _stabilizable(A: np.ndarray, B: np.ndarray) -> bool:
    """PBH test: every eigenvalue with real part >= 0 is controllable through B."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if (
            lam.real >= -1e-9
            and np.linalg.matrix_rank(np.hstack([A - lam * np.eye(n), B]), tol=1e-9 * max(1.0, np.abs(A).max())) < n
        ):
            return False
    return True


def auxiliary_start(problem: GameProblem) -> tuple[np.ndarray, np.ndarray]:
    """Cold start of Algorithm 2: P_u0 from A3 (CARE of A, B_u), P_a0 from A4 (CARE of A - S_u P_u0, B_a).

    A_c(P_u0, P_a0) is then Hurwitz by construction. Each CARE costs ~0.4 ms
    (scipy), so this is for cold starts only.

    When the flight player alone cannot stabilize the system (a state only the morphing player moves: the
    span of the span-state game, whose rate is the morphing input), A3 has no solution; then both start from
    the cooperative solution P of A, [B_u, B_a] (A_c = A - (S_u + S_a) P, Hurwitz), and the sweeps go on
    from there to the Nash pair.
    """
    if not _stabilizable(problem.A, problem.Bu):
        B = np.hstack([problem.Bu, problem.Ba])
        m = problem.Bu.shape[1]
        R = np.zeros((B.shape[1], B.shape[1]))
        R[:m, :m], R[m:, m:] = problem.Ru, problem.Ra
        P0 = _care(problem.A, B, problem.Qu, R, "the cooperative start (the flight player alone cannot stabilize)")
        return P0, P0.copy()
    Pu0 = _care(problem.A, problem.Bu, problem.Qu, problem.Ru, "A3 (flight player alone)")
    Qa = problem.Qa if problem.S_own is None else problem.Qa + Pu0 @ problem.S_own @ Pu0
    Pa0 = _care(
        problem.A - problem.S[0] @ Pu0,
        problem.Ba,
        0.5 * (Qa + Qa.T),
        problem.Ra,
        "A4 (morphing player against the flight player's gain)",
    )
    return Pu0, Pa0


# --------------------------------------------------------------------------- the solver


@dataclass(frozen=True, eq=False)
class NashSolution:
    """A candidate Nash pair and how it was obtained.

    ``residual_u``/``residual_a`` are :func:`coupled_residuals` of the returned
    pair; ``max_real_eig`` is the largest real part of the eigenvalues of
    A_c (1/s). ``status`` is "converged", "max_iter", "deadline", "non_finite"
    or "error: <reason>". Only a ``usable`` solution should be applied.
    """

    Pu: np.ndarray
    Pa: np.ndarray
    Ku: np.ndarray  # u = -Ku x
    Ka: np.ndarray  # a = -Ka x
    iterations: int  # sweeps + accepted Newton steps
    newton_steps: int
    converged: bool
    cold_start: bool
    residual_u: float
    residual_a: float
    max_real_eig: float
    status: str = "converged"
    newton_rejected: int = 0
    elapsed_s: float = 0.0

    @property
    def stabilizing(self) -> bool:
        return bool(self.max_real_eig < 0.0)

    @cached_property
    def finite(self) -> bool:
        # computed once: OnlineNash asks it up to three times per solve (it is frozen, so it cannot change)
        return bool(
            np.isfinite(self.Pu).all()
            and np.isfinite(self.Pa).all()
            and np.isfinite(self.Ku).all()
            and np.isfinite(self.Ka).all()
        )

    @property
    def usable(self) -> bool:
        return self.converged and self.stabilizing and self.finite

    @classmethod
    def failed(
        cls, problem: GameProblem, reason: str, *, cold_start: bool = False, elapsed_s: float = 0.0
    ) -> NashSolution:
        """An unusable placeholder (all NaN) for a solve that raised."""
        return cls.unusable(
            problem.n,
            problem.gain_u.shape[0],
            problem.gain_a.shape[0],
            reason,
            cold_start=cold_start,
            elapsed_s=elapsed_s,
        )

    @classmethod
    def unusable(
        cls, n: int, m_u: int, m_a: int, reason: str, *, cold_start: bool = False, elapsed_s: float = 0.0
    ) -> NashSolution:
        """:meth:`failed` for a game of n states and m_u, m_a inputs."""
        nan = float("nan")
        return cls(
            np.full((n, n), nan),
            np.full((n, n), nan),
            np.full((m_u, n), nan),
            np.full((m_a, n), nan),
            0,
            0,
            False,
            cold_start,
            nan,
            nan,
            nan,
            f"error: {reason}",
            0,
            elapsed_s,
        )


def _evaluate(problem: GameProblem, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A_c and Y_l = P_l S_l P_l + Q_l for the stacked pair P (2, n, n) (player a's with P_u S_own P_u)."""
    SP = problem.S @ P
    Y = P @ SP + problem.Q
    if problem.S_own is not None:
        Y[1] += P[0] @ problem.S_own @ P[0]
    return problem.A - SP[0] - SP[1], Y


def _coupled_residual(P: np.ndarray, Ac: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """F_l = sym(P_l A_c) + P_l S_l P_l + Q_l, stacked (the A_c form of A1-A2)."""
    PA = P @ Ac
    return PA + PA.transpose(0, 2, 1) + Y


def _newton_correction(
    problem: GameProblem, maps: _SymMaps, P: np.ndarray, Ac: np.ndarray, F: np.ndarray
) -> np.ndarray:
    """Newton correction of (F_u, F_a) = 0 in the unknowns, (m, 2).

    dF_u = sym(dP_u A_c) - sym(P_u S_a dP_a) and dF_a = sym(dP_a A_c) - sym(P_a S_u dP_u):
    the diagonal blocks are the sweep's Lyapunov operator M(A_c); the
    off-diagonal ones are M(S_a P_u) and M(S_u P_a), built by the same map.
    Solved as -J d = vech(F).
    """
    m = maps.m
    W = problem.S_cross @ P  # S_a P_u, S_u P_a
    blocks = maps.neg_lyap_map @ np.stack((Ac, W[0], W[1])).reshape(3, -1).T
    negJ = np.empty((2 * m, 2 * m))
    negJ[:m, :m] = negJ[m:, m:] = blocks[:, 0].reshape(m, m)
    negJ[:m, m:] = -blocks[:, 1].reshape(m, m)
    negJ[m:, :m] = -blocks[:, 2].reshape(m, m)
    rhs = F.reshape(2, -1)[:, maps.vech_idx].reshape(2 * m, 1)
    return _solve(negJ, rhs).reshape(2, m).T


def _newton_iterate(problem, maps, P, x, Ac, Y, eps):
    """(P, x, A_c, Y, step) after a Newton step, or None if the step is rejected.

    A step is kept only if it lowers ||F_u||^2 + ||F_a||^2 and keeps A_c
    Hurwitz. A step already below ``eps`` is kept unchecked: it cannot move
    the residual or the spectrum materially, and the solution's own checks
    (residuals, eigenvalues) still run on it.
    """
    F = _coupled_residual(P, Ac, Y)
    try:
        x_new = x + _newton_correction(problem, maps, P, Ac, F)
    except NashSolveError:
        return None
    step = _relative_step(maps, x_new, x)
    if not math.isfinite(step):
        return None
    P_new = _unvech(maps, x_new)
    Ac_new, Y_new = _evaluate(problem, P_new)
    if step > eps:
        F_new = _coupled_residual(P_new, Ac_new, Y_new)
        if not (np.square(F_new).sum() < np.square(F).sum() and _max_real_eig(Ac_new) < 0.0):
            return None
    return P_new, x_new, Ac_new, Y_new, step


def _sweep(problem, maps, Ac, Y):
    """One Lyapunov sweep (eqs. A5, C33): both players against the same A_c, one LU."""
    x_new = _solve(_neg_lyap_matrix(maps, Ac), _vech(maps, Y))
    P_new = _unvech(maps, x_new)
    Ac_new, Y_new = _evaluate(problem, P_new)
    return P_new, x_new, Ac_new, Y_new


def _warm_start(problem: GameProblem, start):
    """(P, A_c, Y) of the start pair if it has the right shape, is finite and keeps A_c Hurwitz."""
    if start is None:
        return None
    try:
        P = np.stack((np.asarray(start[0], dtype=float), np.asarray(start[1], dtype=float)))
    except (TypeError, ValueError, IndexError):
        return None
    n = problem.n
    if P.shape != (2, n, n) or not np.isfinite(P).all():
        return None
    Ac, Y = _evaluate(problem, P)
    return (P, Ac, Y) if _max_real_eig(Ac) < 0.0 else None


def _check_settings(eps: float, max_iter: int, newton_switch: float, newton_after: int) -> None:
    if not eps > 0 or max_iter < 1 or not newton_switch > 0 or newton_after < 0:
        raise NashInputError(
            f"solve_nash needs eps > 0, max_iter >= 1, newton_switch > 0 and newton_after >= 0, "
            f"got eps={eps}, max_iter={max_iter}, newton_switch={newton_switch}, "
            f"newton_after={newton_after}"
        )


def solve_nash(
    problem: GameProblem,
    start: Sequence[np.ndarray] | None = None,
    *,
    eps: float = DEFAULT_EPS,
    max_iter: int = DEFAULT_MAX_ITER,
    deadline: float | None = None,
    newton: bool = True,
    newton_switch: float = DEFAULT_NEWTON_SWITCH,
    newton_after: int = DEFAULT_NEWTON_AFTER,
    callback: Callable[[int, np.ndarray, np.ndarray, str], None] | None = None,
    residuals: bool = True,
) -> NashSolution:
    """Stabilizing Nash pair of ``problem`` by Lyapunov sweeps (Algorithm 2), then Newton.

    start: None for a cold start from :func:`auxiliary_start`, or (P_u, P_a),
        used only if A_c(P_u, P_a) is Hurwitz (Algorithm 3 step 2ii); otherwise
        the solve starts cold and says so in ``cold_start``.
    eps: relative step tolerance (module docstring).
    deadline: a time.perf_counter() value; checked after every iterate, so at
        least one iterate is computed and the overrun is at most one iterate
        (the CAREs of a cold start are not interruptible).
    newton: allow Newton steps once the relative sweep step is below
        ``newton_switch`` or after ``newton_after`` sweeps (module docstring).
        After a Newton step below sqrt(eps) the next iterate is a sweep:
        Newton's error is then ~step^2, and the cheaper sweep confirms it.
    callback: called with (iteration, P_u, P_a, "sweep" | "newton") after each
        iterate, for convergence studies and logging.
    residuals: compute the returned pair's residuals (~20 us); the online solver
        skips them (NaN) since ``usable`` does not depend on them.

    Iterations that stop without converging (max_iter, deadline, non-finite)
    return a solution with ``converged`` False. Raises NashSolveError when no
    iterate can be formed (a CARE of the cold start fails, a Lyapunov system
    is singular) and NashInputError for bad settings.
    """
    _check_settings(eps, max_iter, newton_switch, newton_after)
    t0 = time.perf_counter()
    maps = _sym_maps(problem.n)
    warm = _warm_start(problem, start)
    cold = warm is None
    if cold:
        P = np.stack(auxiliary_start(problem))
        Ac, Y = _evaluate(problem, P)
    else:
        P, Ac, Y = warm
    x = _vech(maps, P)

    iterations = newton_steps = rejected = sweeps_since_try = 0
    switch, wait = newton_switch, newton_after
    newton_threshold = math.sqrt(eps)
    try_newton = False
    status = "max_iter"
    while iterations < max_iter:
        kind = "sweep"
        if try_newton:
            sweeps_since_try = 0
            out = _newton_iterate(problem, maps, P, x, Ac, Y, eps)
            if out is None:
                rejected += 1
                switch *= 0.1  # sweep closer before the next try
                wait *= 2
                newton = rejected < MAX_NEWTON_REJECTS
            else:
                P, x, Ac, Y, step = out
                kind = "newton"
                newton_steps += 1
        if kind == "sweep":
            P, x_new, Ac, Y = _sweep(problem, maps, Ac, Y)
            step = _relative_step(maps, x_new, x)
            x = x_new
            sweeps_since_try += 1
        iterations += 1
        if callback is not None:
            callback(iterations, P[0], P[1], kind)
        if not math.isfinite(step):
            status = "non_finite"
            break
        if step <= eps:
            status = "converged"
            break
        if deadline is not None and time.perf_counter() > deadline:
            status = "deadline"
            break
        if kind == "newton":
            try_newton = newton and step > newton_threshold
        else:
            try_newton = newton and (step < switch or sweeps_since_try >= wait)

    Pu, Pa = P[0].copy(), P[1].copy()
    finite = bool(np.isfinite(P).all())
    res_u, res_a = _relative_residuals(problem, P, Ac, Y) if finite and residuals else (float("nan"), float("nan"))
    return NashSolution(
        Pu,
        Pa,
        problem.gain_u @ Pu,
        problem.gain_a @ Pa,
        iterations,
        newton_steps,
        status == "converged",
        cold,
        res_u,
        res_a,
        _max_real_eig(Ac),
        status,
        rejected,
        time.perf_counter() - t0,
    )


def lyapunov_step(problem: GameProblem, Pu: np.ndarray, Pa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sweep of Algorithm 2 (eqs. A5, C33): both players against A_c(P_u, P_a)."""
    maps = _sym_maps(problem.n)
    Ac, Y = _evaluate(problem, np.stack((np.asarray(Pu, dtype=float), np.asarray(Pa, dtype=float))))
    P_new = _sweep(problem, maps, Ac, Y)[0]
    return P_new[0], P_new[1]


# --------------------------------------------------------------------------- compiled

_local = threading.local()  # per-thread work arrays: a flyable check solves on a worker thread


def _compiled_buffers(n: int):
    from morph_core.kernels import nash as _kn

    cache = getattr(_local, "buffers", None)
    if cache is None:
        cache = _local.buffers = {}
    if n not in cache:
        cache[n] = _kn.Buffers(n)
    return cache[n]


def _solve_error() -> NashSolveError:
    return NashSolveError(
        "singular linear system (dgesv info != 0): A_c has eigenvalues "
        "summing to zero, so the Lyapunov equation has no unique solution"
    )


def solve_nash_compiled(
    problem: GameProblem,
    start: Sequence[np.ndarray] | None = None,
    *,
    eps: float = DEFAULT_EPS,
    max_iter: int = DEFAULT_MAX_ITER,
    deadline: float | None = None,
    newton: bool = True,
    newton_switch: float = DEFAULT_NEWTON_SWITCH,
    newton_after: int = DEFAULT_NEWTON_AFTER,
    callback: Callable[[int, np.ndarray, np.ndarray, str], None] | None = None,
    residuals: bool = True,
) -> NashSolution:
    """:func:`solve_nash` with its iterations on the compiled kernel (:mod:`morph_core.kernels.nash`):
    the same control flow, the same iterates to rounding, the same errors. The cold start's
    CAREs stay scipy's. With a ``callback`` (a hook per iterate), or a morphing player with an objective of its
    own (``Rau``, which the kernel does not know), this is :func:`solve_nash` itself."""
    if callback is not None or problem.S_own is not None:
        return solve_nash(
            problem,
            start,
            eps=eps,
            max_iter=max_iter,
            deadline=deadline,
            newton=newton,
            newton_switch=newton_switch,
            newton_after=newton_after,
            callback=callback,
            residuals=residuals,
        )
    _check_settings(eps, max_iter, newton_switch, newton_after)
    from morph_core.kernels import nash as _kn

    t0 = time.perf_counter()
    n = problem.n
    b = _compiled_buffers(n)
    b.A[...], b.S[...], b.Q[...] = problem.A, problem.S, problem.Q
    has_start = False
    if start is not None:
        try:
            P = np.stack((np.asarray(start[0], dtype=float), np.asarray(start[1], dtype=float)))
        except (TypeError, ValueError, IndexError):
            P = None
        if P is not None and P.shape == (2, n, n) and np.isfinite(P).all():
            b.P[...] = P
            has_start = True
    ist, fst = b.ist, b.fst

    def begin(with_start: bool) -> None:
        ist[:] = 0
        ist[_kn.IST_WAIT], ist[_kn.IST_NEWTON] = newton_after, int(bool(newton))
        ist[_kn.IST_MAX_ITER], ist[_kn.IST_HAS_START] = max_iter, int(with_start)
        ist[_kn.IST_LIMIT] = 1 if deadline is not None else max_iter
        fst[:] = 0.0
        fst[_kn.FST_EPS], fst[_kn.FST_SWITCH], fst[_kn.FST_NEWTON_THRESHOLD] = eps, newton_switch, math.sqrt(eps)
        b.run()

    cold = True
    if has_start:
        begin(True)
        cold = ist[_kn.IST_STATUS] == _kn.NEED_COLD
    if cold:
        b.P[0], b.P[1] = auxiliary_start(problem)
        begin(False)
    while ist[_kn.IST_STATUS] == _kn.RUNNING:  # paused: after each iterate with a deadline, or at max_iter
        if deadline is not None and time.perf_counter() > deadline:
            ist[_kn.IST_STATUS] = _kn.DEADLINE
        elif ist[_kn.IST_ITERATIONS] >= max_iter:
            ist[_kn.IST_STATUS] = _kn.MAX_ITER
        else:
            b.run()
            continue
        b.final_eig()
    status = int(ist[_kn.IST_STATUS])
    if status == _kn.SINGULAR:
        raise _solve_error()
    P = b.P.copy()
    Pu, Pa = P[0], P[1]
    finite = bool(np.isfinite(P).all())
    res_u, res_a = (
        _relative_residuals(problem, P, b.Ac.copy(), b.Y.copy())
        if finite and residuals
        else (float("nan"), float("nan"))
    )
    return NashSolution(
        Pu,
        Pa,
        problem.gain_u @ Pu,
        problem.gain_a @ Pa,
        int(ist[_kn.IST_ITERATIONS]),
        int(ist[_kn.IST_NEWTON_STEPS]),
        status == _kn.CONVERGED,
        cold,
        res_u,
        res_a,
        float(fst[_kn.FST_MAX_REAL_EIG]),
        _kn.STATUS_NAMES[status],
        int(ist[_kn.IST_REJECTED]),
        time.perf_counter() - t0,
    )


def default_solver() -> Callable[..., NashSolution]:
    """The solver the switch asks for: :func:`solve_nash_compiled`, or :func:`solve_nash` (numpy)."""
    return solve_nash_compiled if kernels.enabled() else solve_nash


# --------------------------------------------------------------------------- Algorithm 3


class OnlineNash:
    """Algorithm 3 around :func:`solve_nash`: warm starts, a budget, counters.

    The budget of a solve is a wall-clock time (real time) or only an iteration
    count (``time_budget_s`` None: lockstep, where the result must not depend on
    how loaded the machine is): ``max_iter`` for a warm start, ``cold_max_iter``
    for a cold one.

    Holds the last usable pair and warm-starts from it while it keeps A_c
    Hurwitz; otherwise the solve starts cold from A3-A4. Cold restarts (cold
    starts while a pair is held) can land on another Nash branch and make the
    gains jump, so they are counted apart. A cold solve gets at least
    ``cold_budget_s``; a solve that stopped stabilizing but unconverged (the
    deadline) leaves its iterate as the next start (``seed``), never as gains.

    ``solve`` never raises for numerical trouble: an exception of the solver
    (LinAlgError, NashSolveError, FloatingPointError, ValueError) is caught,
    its message kept in ``last_error``, and an unusable all-NaN solution is
    returned. Invalid input still raises NashInputError, from
    :class:`GameProblem` or from here. Only usable solutions replace the held
    pair; iteration counts and solve times go to bounded histories for
    :meth:`stats`. Each unusable solve
    is counted once, under its first reason in the order exceptions,
    non_finite, not_converged, not_stabilizing. The caller chooses the fallback
    (last good gains, then LQR) when ``usable`` is False.

    ``solver`` replaces the default (same signature as :func:`solve_nash`): :func:`default_solver`,
    the compiled one unless ``MORPH_COMPILED=0``.
    """

    COUNTERS = (
        "solves",
        "usable",
        "cold_starts",
        "cold_restarts",
        "not_converged",
        "not_stabilizing",
        "non_finite",
        "exceptions",
    )

    def __init__(
        self,
        *,
        max_iter: int = DEFAULT_MAX_ITER,
        newton: bool = True,
        newton_switch: float = DEFAULT_NEWTON_SWITCH,
        newton_after: int = DEFAULT_NEWTON_AFTER,
        solver: Callable[..., NashSolution] | None = None,
        history: int = 100_000,
        residuals: bool = True,
        cold_budget_s: float = 0.02,
        cold_max_iter: int = DEFAULT_MAX_ITER,
    ):
        self.max_iter = max_iter
        self.cold_max_iter = cold_max_iter
        self.residuals = residuals
        self.cold_budget_s = cold_budget_s
        self.newton = newton
        self.newton_switch = newton_switch
        self.newton_after = newton_after
        self.solver = solver or default_solver()
        self.iteration_history: deque[int] = deque(maxlen=history)
        self.solve_time_history_s: deque[float] = deque(maxlen=history)
        self.reset()

    def reset(self) -> None:
        """Forget the held pair and zero the counters."""
        self.last: NashSolution | None = None
        self.seed: tuple[np.ndarray, np.ndarray] | None = None  # stabilizing, not converged
        self.counters = dict.fromkeys(self.COUNTERS, 0)
        self.last_error = ""
        self.iteration_history.clear()
        self.solve_time_history_s.clear()

    def solve(
        self, problem: GameProblem, time_budget_s: float | None, eps: float = DEFAULT_EPS, max_iter: int | None = None
    ) -> NashSolution:
        """One control step's solve (Algorithm 3 steps 2-6) within ``time_budget_s`` of wall clock, or,
        with None, within ``max_iter`` iterations alone (default ``self.max_iter``; cold starts
        ``self.cold_max_iter``), so the same problem always gives the same answer."""
        if not isinstance(problem, GameProblem):
            raise NashInputError(f"OnlineNash.solve needs a GameProblem, got {type(problem).__name__}")
        if (time_budget_s is not None and not time_budget_s > 0) or not eps > 0:
            raise NashInputError(f"time_budget_s (or None) and eps must be > 0, got {time_budget_s}, {eps}")
        if max_iter is not None and max_iter < 1:
            raise NashInputError(f"max_iter must be >= 1, got {max_iter}")
        t0 = time.perf_counter()
        start, held, iterations, deadline = self.begin(problem.n, time_budget_s, max_iter, t0)
        try:
            sol = self.solver(
                problem,
                start,
                eps=eps,
                max_iter=iterations,
                deadline=deadline,
                newton=self.newton,
                newton_switch=self.newton_switch,
                newton_after=self.newton_after,
                residuals=self.residuals,
            )
        except self.SOLVER_ERRORS as exc:
            return self.failed(
                exc,
                held,
                lambda reason, elapsed_s: NashSolution.failed(
                    problem, reason, cold_start=start is None, elapsed_s=elapsed_s
                ),
                t0,
            )
        return self.finish(sol, held, t0)

    # The solver's numerical trouble: caught, counted, never raised out of a control step.
    SOLVER_ERRORS = (np.linalg.LinAlgError, NashSolveError, FloatingPointError, ValueError)

    def begin(self, n: int, time_budget_s: float | None, max_iter: int | None, t0: float):
        """Algorithm 3's start of one solve of n states, counted: (the start pair or None, whether a
        usable pair is held, the iteration budget, the deadline or None). :meth:`solve` is
        begin, the solver, then :meth:`finish` (or :meth:`failed`); a caller that runs its own
        (compiled) solver does the same three."""
        held = self.last is not None and self.last.Pu.shape == (n, n)
        start = (self.last.Pu, self.last.Pa) if held and self.last is not None else None
        if start is None and self.seed is not None and self.seed[0].shape == (n, n):
            start = self.seed
        # A cold start's two CAREs alone take ~1 ms: cut off by a warm step's budget, it would
        # never leave a pair to warm-start from, and every later step would start cold again.
        iterations = (max_iter or self.max_iter) if start is not None else max(max_iter or 0, self.cold_max_iter)
        deadline = None
        if time_budget_s is not None:
            deadline = t0 + (time_budget_s if start is not None else max(time_budget_s, self.cold_budget_s))
        self.counters["solves"] += 1
        return start, held, iterations, deadline

    def failed(self, exc: Exception, held: bool, placeholder, t0: float) -> NashSolution:
        """Book a solve that raised: ``placeholder(reason, elapsed_s)`` gives the unusable solution."""
        self.counters["exceptions"] += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        sol = placeholder(self.last_error, time.perf_counter() - t0)
        self._count_start(sol, held)
        return sol

    def finish(self, sol: NashSolution, held: bool, t0: float) -> NashSolution:
        """Book a solver's result: counters, histories, the held pair (usable) or seed (stabilizing)."""
        c = self.counters
        self._count_start(sol, held)
        self.iteration_history.append(sol.iterations)
        self.solve_time_history_s.append(time.perf_counter() - t0)
        finite, stabilizing = sol.finite, sol.stabilizing
        if not finite:
            c["non_finite"] += 1
        elif not sol.converged:
            c["not_converged"] += 1
        elif not stabilizing:
            c["not_stabilizing"] += 1
        else:
            c["usable"] += 1
            self.last, self.seed = sol, None
            return sol
        if finite and stabilizing:
            self.seed = (sol.Pu, sol.Pa)  # never applied; only the next solve's start
        return sol

    def _count_start(self, sol: NashSolution, held: bool) -> None:
        if sol.cold_start:
            self.counters["cold_starts"] += 1
            self.counters["cold_restarts"] += int(held)

    def stats(self) -> dict:
        """Counters plus median/max iterations and solve times (for telemetry and benchmarks)."""
        out: dict = dict(self.counters)
        if self.iteration_history:
            it = np.fromiter(self.iteration_history, dtype=float)
            ts = np.fromiter(self.solve_time_history_s, dtype=float)
            out.update(
                iterations_median=float(np.median(it)),
                iterations_max=int(it.max()),
                solve_time_median_s=float(np.median(ts)),
                solve_time_max_s=float(ts.max()),
            )
        return out
