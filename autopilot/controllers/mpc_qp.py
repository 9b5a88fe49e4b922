"""The MPC's quadratic program over one horizon, kept set up in OSQP and updated in place each solve.

In deviations from the target's trim (dx = x - x_e, du = u - u_e, u = [elevator rad, throttle %, span]),
stages k = 0..N-1 of length dt, the variables are z = [dx_0..dx_N, du_0..du_(N-1), s_1..s_N] and the
problem is

    min  sum_k dt/2 (dx_k' Q dx_k + du_k' R du_k) + 1/2 dx_N' P_f dx_N + sum_k dt w (s_k + s_k^2)
    s.t. dx_0 = x_0                                             (the measured state)
         dx_(k+1) = Phi_k dx_k + GB_k du_k + d_k                (the model, linearized along the horizon)
         lo <= du_k <= hi                                        (every actuator's travel)
         |du_k - du_(k-1)| <= rate dt,  |du_0 - du_prev| <= rate dt   (every actuator's rate)
         dV_k + s_k,V >= V_floor,  dalpha_k - s_k,alpha <= alpha_ceiling,  s >= 0   (soft state constraints)

(the slacks in the units of :data:`X_UNIT`: 1 m/s of airspeed, 0.01 rad of alpha).

The sparsity pattern never changes: Phi_k and GB_k are dense blocks whose values are written into the
constraint matrix's CSC data at positions found once (:class:`_Pattern`), the terminal weight P_f likewise
into the cost's; OSQP then refactors its KKT matrix and starts from the warm start it is given. The stage
cost is J's integrand by the rectangle rule at the samples (J's own weights Q, R, the span's weight in R);
P_f is the discrete LQR's Riccati solution at the trim, so the tail beyond the horizon is costed as the
LQR would fly it.

OSQP settings that keep a solve a pure function of its data (lockstep): ``adaptive_rho`` 1 (rho adapted
every ``adaptive_rho_interval`` iterations; mode 2 would time it by the setup's wall clock), a fixed
``max_iter``, and a ``time_limit`` only in real time. No polishing (its cost is a second factorization;
the plan's first move is projected onto the travel and rate bounds exactly by the controller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

N_X, N_U, N_S = 5, 3, 2  # states, inputs, soft constraints per stage (airspeed floor, alpha ceiling)
V_ROW, ALPHA_ROW = 0, 1  # their state rows
#: the unit OSQP sees each quantity in (variables and constraint rows are scaled by it): 1 m/s, 0.01 rad,
#: 0.01 rad, 0.01 rad/s, 1 m; 0.01 rad of elevator, 1 % of throttle, 0.01 of span. Without it a cold solve took
#: ~400 ADMM iterations instead of ~100, and OSQP's tolerance, absolute in these units, would let the plan's
#: span leave its travel by a few hundredths.
X_UNIT = (1.0, 0.01, 0.01, 0.01, 1.0)
U_UNIT = (0.01, 1.0, 0.01)
INFINITY = 1e30  # OSQP's infinity
NO_TIME_LIMIT = 1e10  # OSQP's default: no wall-clock limit (lockstep)
ADAPTIVE_RHO_ITERATIONS = 1  # OSQP_ADAPTIVE_RHO_UPDATE_ITERATIONS
SOLVED = "solved"


@dataclass(frozen=True)
class QpSolution:
    """One solve: OSQP's status and iterations, the plan in deviations (X (N+1, 5), U (N, 3), S (N, 2)), the raw
    primal z and dual y (the next warm start) and OSQP's residuals (its own scaled-back inf-norms)."""

    status: str
    iterations: int
    X: np.ndarray
    U: np.ndarray
    S: np.ndarray
    z: np.ndarray
    y: np.ndarray
    prim_res: float
    dual_res: float
    objective: float

    @property
    def solved(self) -> bool:
        return self.status == SOLVED and bool(np.isfinite(self.z).all())


class _Pattern:
    """A sparse matrix assembled from blocks, with the CSC data position of every block entry."""

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.count = 0

    def block(self, r0: int, c0: int, values) -> np.ndarray:
        """Place a dense block at (r0, c0); returns the entries' indices (shape of the block) for :meth:`build`."""
        values = np.atleast_2d(np.asarray(values, dtype=float))
        r, c = np.indices(values.shape)
        self.rows.append((r + r0).ravel())
        self.cols.append((c + c0).ravel())
        self.vals.append(values.ravel())
        idx = np.arange(self.count, self.count + values.size).reshape(values.shape)
        self.count += values.size
        return idx

    def diagonal(self, r0: int, c0: int, values) -> np.ndarray:
        values = np.asarray(values, dtype=float).ravel()
        k = np.arange(len(values))
        self.rows.append(k + r0)
        self.cols.append(k + c0)
        self.vals.append(values)
        idx = np.arange(self.count, self.count + len(values))
        self.count += len(values)
        return idx

    def upper(self, r0: int, c0: int, n: int) -> np.ndarray:
        """Place the upper triangle of an n x n block at (r0, c0) (values set later), entries in
        ``np.triu_indices(n)`` order; returns their indices."""
        i, j = np.triu_indices(n)
        self.rows.append(i + r0)
        self.cols.append(j + c0)
        self.vals.append(np.zeros(len(i)))
        idx = np.arange(self.count, self.count + len(i))
        self.count += len(i)
        return idx

    def build(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """(the CSC matrix, position in its data of each entry index); explicit zeros are kept."""
        rows, cols, vals = (np.concatenate(v) for v in (self.rows, self.cols, self.vals))
        tags = sp.coo_matrix((np.arange(1, self.count + 1, dtype=float), (rows, cols)), shape=self.shape).tocsc()
        tags.sort_indices()
        position = np.empty(self.count, dtype=np.int64)
        position[tags.data.astype(np.int64) - 1] = np.arange(self.count)
        data = np.empty(self.count)
        data[position] = vals
        return sp.csc_matrix((data, tags.indices.copy(), tags.indptr.copy()), shape=self.shape), position


class HorizonQp:
    """The program of the module docstring for horizon ``N`` and stage ``dt_s``, set up once in OSQP.

    OSQP sees it in the units :data:`X_UNIT` and :data:`U_UNIT` (z_osqp = z / unit, each constraint row in the
    unit of its quantity); :meth:`solve` takes and returns physical deviations, :meth:`data` gives the program
    as OSQP has it (for its KKT conditions)."""

    def __init__(self, N: int, dt_s: float, Q, R, P_f, soft_weight: float, eps: float):
        import osqp  # imported here: the controller interface stays cheap to import

        if N < 1 or not dt_s > 0:
            raise ValueError(f"horizon needs N >= 1 stages of dt > 0, got N = {N}, dt = {dt_s}")
        self.N, self.dt_s = N, dt_s
        nx, nu = (N + 1) * N_X, N * N_U
        self.n = nx + nu + N * N_S
        self.ix, self.iu, self.isl = 0, nx, nx + nu  # variable offsets
        self.xu, self.uu = np.array(X_UNIT), np.array(U_UNIT)
        # --- cost (scaled: Q u_x^2, R u_u^2; a slack's unit is its state's, so its penalty is w dt (s + s^2))
        Pp = _Pattern((self.n, self.n))
        for k in range(1, N):
            Pp.diagonal(k * N_X, k * N_X, np.asarray(Q, dtype=float) * dt_s * self.xu**2)
        pf = Pp.upper(N * N_X, N * N_X, N_X)  # values set by set_terminal
        Pp.diagonal(self.iu, self.iu, np.tile(np.asarray(R, dtype=float) * dt_s * self.uu**2, N))
        Pp.diagonal(self.isl, self.isl, np.full(N * N_S, 2.0 * dt_s * soft_weight))
        self.P, p_pos = Pp.build()
        self._pf_pos = p_pos[pf]
        self.q = np.zeros(self.n)
        self.q[self.isl :] = dt_s * soft_weight
        # --- constraints
        self.r_init, self.r_dyn = 0, N_X
        self.r_u = self.r_dyn + N * N_X
        self.r_du = self.r_u + N * N_U
        self.r_soft = self.r_du + (N - 1) * N_U
        self.r_s = self.r_soft + N * N_S
        self.m = self.r_s + N * N_S
        Ap = _Pattern((self.m, self.n))
        Ap.diagonal(self.r_init, 0, np.ones(N_X))
        dyn = []
        for k in range(N):
            r = self.r_dyn + k * N_X
            dyn.append((Ap.block(r, k * N_X, np.ones((N_X, N_X))), Ap.block(r, self.iu + k * N_U, np.ones((N_X, N_U)))))
            Ap.diagonal(r, (k + 1) * N_X, -np.ones(N_X))
        Ap.diagonal(self.r_u, self.iu, np.ones(nu))
        for k in range(1, N):
            r = self.r_du + (k - 1) * N_U
            Ap.diagonal(r, self.iu + k * N_U, np.ones(N_U))
            Ap.diagonal(r, self.iu + (k - 1) * N_U, -np.ones(N_U))
        for k in range(N):
            r = self.r_soft + k * N_S
            Ap.block(r, (k + 1) * N_X + V_ROW, [[1.0]])
            Ap.block(r, self.isl + k * N_S, [[1.0]])
            Ap.block(r + 1, (k + 1) * N_X + ALPHA_ROW, [[1.0]])
            Ap.block(r + 1, self.isl + k * N_S + 1, [[-1.0]])
        Ap.diagonal(self.r_s, self.isl, np.ones(N * N_S))
        self.A, a_pos = Ap.build()
        self._dyn_pos = np.concatenate([np.concatenate([a_pos[p].ravel(), a_pos[g].ravel()]) for p, g in dyn])
        # Phi and GB in OSQP's units: row i divided by x_unit_i, column j times x_unit_j (u_unit_j)
        self._phi_scale = (self.xu[None, :] / self.xu[:, None]).ravel()
        self._gb_scale = (self.uu[None, :] / self.xu[:, None]).ravel()
        self.l = np.full(self.m, -INFINITY)
        self.u = np.full(self.m, INFINITY)
        self.l[self.r_s :] = 0.0
        self._budget: tuple[int, float] | tuple[None, None] = (None, None)
        self._solver = osqp.OSQP()
        self._solver.setup(
            self.P,
            self.q,
            self.A,
            self.l,
            self.u,
            verbose=False,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=100,
            polishing=False,
            warm_starting=True,
            adaptive_rho=ADAPTIVE_RHO_ITERATIONS,
            adaptive_rho_interval=25,
            check_termination=5,
            time_limit=NO_TIME_LIMIT,
            scaling=10,
        )
        self.set_terminal(P_f)

    def set_terminal(self, P_f) -> None:
        """The terminal weight (5, 5), symmetric positive semidefinite: the LQR's Riccati solution at the trim."""
        P_f = np.asarray(P_f, dtype=float)
        if P_f.shape != (N_X, N_X) or not np.isfinite(P_f).all() or not np.allclose(P_f, P_f.T, rtol=1e-9, atol=0):
            raise ValueError("the terminal weight must be a finite symmetric 5 x 5 matrix")
        self.P.data[self._pf_pos] = (P_f * np.outer(self.xu, self.xu))[np.triu_indices(N_X)]
        self._solver.update(Px=self.P.data)

    def set_model(self, Phi, GB, d) -> None:
        """The model along the horizon (Phi (N, 5, 5), GB (N, 5, 3), d (N, 5), physical deviations): written
        into the constraint matrix (OSQP refactors its KKT matrix) and the dynamics rows' bounds."""
        N, xu = self.N, self.xu
        self.A.data[self._dyn_pos] = np.concatenate(
            [Phi.reshape(N, -1) * self._phi_scale, GB.reshape(N, -1) * self._gb_scale], axis=1
        ).ravel()
        self.l[self.r_dyn : self.r_u] = self.u[self.r_dyn : self.r_u] = (-np.asarray(d) / xu).ravel()
        self._solver.update(Ax=self.A.data)

    def solve(
        self,
        x0,
        lo,
        hi,
        rate,
        u_prev,
        v_floor: float,
        alpha_ceiling: float,
        warm=None,
        *,
        max_iter: int,
        time_limit_s: float | None = None,
    ) -> QpSolution:
        """Solve, on the model of the last :meth:`set_model`, for deviation state ``x0`` (5,), travel
        ``lo``/``hi`` (3,), ``rate`` (3,) per stage (units per dt), the last command ``u_prev`` (3,) or None,
        the soft bounds (deviations; +-inf: off) and ``warm`` (the ``z``, ``y`` of a solution, e.g.
        :meth:`shifted`) or None. All in physical units."""
        N, xu, uu = self.N, self.xu, self.uu
        l, u = self.l, self.u
        l[:N_X] = u[:N_X] = x0 / xu
        lo_k, hi_k = np.tile(lo, (N, 1)), np.tile(hi, (N, 1))
        if u_prev is not None:  # the first move: travel and rate at once (the travel wins)
            lo_k[0] = np.minimum(np.maximum(lo, u_prev - rate), hi)
            hi_k[0] = np.maximum(np.minimum(hi, u_prev + rate), lo)
        l[self.r_u : self.r_du], u[self.r_u : self.r_du] = (lo_k / uu).ravel(), (hi_k / uu).ravel()
        l[self.r_du : self.r_soft] = np.tile(-rate / uu, N - 1)
        u[self.r_du : self.r_soft] = np.tile(rate / uu, N - 1)
        l[self.r_soft : self.r_s : 2] = max(v_floor / xu[V_ROW], -INFINITY)
        u[self.r_soft + 1 : self.r_s : 2] = min(alpha_ceiling / xu[ALPHA_ROW], INFINITY)
        s = self._solver
        s.update(l=l, u=u)
        budget = (int(max_iter), NO_TIME_LIMIT if time_limit_s is None else float(time_limit_s))
        if budget != self._budget:
            s.update_settings(max_iter=budget[0], time_limit=budget[1])
            self._budget = budget
        if warm is not None:
            s.warm_start(x=warm[0], y=warm[1])
        else:
            s.warm_start(x=np.zeros(self.n), y=np.zeros(self.m))
        r = s.solve(raise_error=False)
        z = np.array(r.x, dtype=float) if r.x is not None else np.full(self.n, math.nan)
        y = np.array(r.y, dtype=float) if r.y is not None else np.full(self.m, math.nan)
        return QpSolution(
            r.info.status,
            int(r.info.iter),
            z[: self.iu].reshape(N + 1, N_X) * xu,
            z[self.iu : self.isl].reshape(N, N_U) * uu,
            z[self.isl :].reshape(N, N_S) * np.array([xu[V_ROW], xu[ALPHA_ROW]]),
            z,
            y,
            float(r.info.prim_res),
            float(r.info.dual_res),
            float(r.info.obj_val),
        )

    def data(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(P (full, symmetric), q, A, l, u) of the last solve as OSQP has it (its units; its z and y satisfy
        the KKT conditions of this program)."""
        P = self.P + sp.triu(self.P, 1).T
        return P.tocsc(), self.q.copy(), self.A.copy(), self.l.copy(), self.u.copy()

    def pack(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        """A warm start (z, y) in OSQP's units from a plan in physical deviations (X (N+1, 5), U (N, 3)) with
        no soft constraint violated: the slacks 0 and their bounds' multipliers -q, what they are at the
        optimum then (so a plan that is optimal is recognized at the first check). A cold start's warm start."""
        z = np.zeros(self.n)
        z[: self.iu] = (np.asarray(X, dtype=float) / self.xu).ravel()
        z[self.iu : self.isl] = (np.asarray(U, dtype=float) / self.uu).ravel()
        y = np.zeros(self.m)
        y[self.r_s :] = -self.q[self.isl :]
        return z, y

    def shifted(self, sol: QpSolution, stages: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """The warm start ``stages`` control instants after ``sol`` was solved: its primal and dual moved on by
        that many stages, the last stage repeated."""
        N = self.N

        def shift(v, start, count, width):
            b = v[start : start + count * width].reshape(count, width)
            k = min(stages, count - 1)
            v[start : start + count * width] = np.vstack([b[k:], np.repeat(b[-1:], k, axis=0)]).ravel()

        z, y = sol.z.copy(), sol.y.copy()
        shift(z, self.ix, N + 1, N_X)
        shift(z, self.iu, N, N_U)
        shift(z, self.isl, N, N_S)
        shift(y, self.r_dyn, N, N_X)
        shift(y, self.r_u, N, N_U)
        if N > 1:
            shift(y, self.r_du, N - 1, N_U)
        shift(y, self.r_soft, N, N_S)
        shift(y, self.r_s, N, N_S)
        y[:N_X] = 0.0
        return z, y
