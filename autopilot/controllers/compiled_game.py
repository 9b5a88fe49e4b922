"""The coordinated controller's step on compiled kernels: one call for A(x), the game and its Nash pair.

:class:`CompiledGame` is what :class:`~.csdre.CsdreController` uses when the kernels are on
(``MORPH_COMPILED``, :mod:`morph_core.kernels`) and its solver is the default one: the
numbers of ``SdcModel.at`` + ``GameProblem`` + ``solve_nash`` come out of
:func:`morph_core.kernels.game.step` (the same to rounding), and the books are kept by the
controller's :class:`~.nash.OnlineNash` exactly as for its own solves (:meth:`OnlineNash.begin`,
``finish``, ``failed``): the same counters, histories, held pair and seed, the same errors
caught, cold starts by the same CAREs (scipy), the same wall-clock deadline in real time
(checked between two iterates) and none in lockstep.

The command itself (u = u_e - K_u (x - x_e) and, in manifold mode with the linear span map,
the span) is :func:`morph_core.kernels.command.game`, called by the controller.

:class:`CompiledSpanGame` does the same for the span-state designs (the default of ``csdre_manifold``,
``csdre_paper`` and ``sdre_coop``): the six-state game z = [x; xi] and its Nash pair, or for ``sdre_coop``
the joint Riccati equation by Kleinman's iteration, from :mod:`morph_core.kernels.span_game`, with the
books of :func:`~.nash.solve_nash_compiled` and :func:`~.sdre_coop.solve_joint_compiled` (the same
statuses, counters, cold starts by the same CAREs and deadline checks between two iterates).
"""

from __future__ import annotations

import time

import numpy as np

from morph_core.kernels import Preload
from morph_core.kernels import game as _kg
from morph_core.kernels import nash as _kn
from morph_core.kernels import span_game as _ks

from .nash import GameProblem, NashSolution, OnlineNash, _solve_error, auxiliary_start

N = 5
N_U = 2
_new_object = object.__new__


def _solution(
    Pu, Pa, Ku, Ka, iterations, newton_steps, converged, cold_start, max_real_eig, status, rejected, elapsed_s, finite
) -> NashSolution:
    """A NashSolution filled directly (a frozen dataclass of 14 fields costs ~3 us through __init__),
    with its cached ``finite`` already known from the kernel."""
    sol = _new_object(NashSolution)
    d = sol.__dict__
    d["Pu"], d["Pa"], d["Ku"], d["Ka"] = Pu, Pa, Ku, Ka
    d["iterations"], d["newton_steps"], d["converged"], d["cold_start"] = (
        iterations,
        newton_steps,
        converged,
        cold_start,
    )
    d["residual_u"] = d["residual_a"] = float("nan")  # the online solver does not compute them
    d["max_real_eig"], d["status"], d["newton_rejected"], d["elapsed_s"] = max_real_eig, status, rejected, elapsed_s
    d["finite"] = finite
    return sol


class _OnlineSolve:
    """OnlineNash's books around a compiled ``_solve`` (begin, the kernels, finish or failed), and the start
    pair put into the Nash buffer only when it does not hold it already."""

    n: int
    m_a: int
    nb: _kn.Buffers
    _in_buffer: tuple[np.ndarray, np.ndarray] | None
    _loading: Preload | None
    _Ku: np.ndarray  # views of the kernel's work array: the gains and the finite flag the solve writes
    _Ka: np.ndarray
    _finite: np.ndarray
    _template: GameProblem | None

    def solve(
        self, online: OnlineNash, x_n: np.ndarray, time_budget_s: float | None, eps: float, max_iter: int
    ) -> NashSolution:
        """OnlineNash.solve of the game at x_n (checked by the caller), on the kernels."""
        if self._loading is not None:  # the kernels' load is the start-up's, not this step's budget
            self._loading.wait()
            self._loading = None
        t0 = time.perf_counter()
        start, held, iterations, deadline = online.begin(self.n, time_budget_s, max_iter, t0)
        try:
            sol = self._solve(online, x_n, start, iterations, deadline, eps, t0)
        except online.SOLVER_ERRORS as exc:
            self._in_buffer = None
            return online.failed(
                exc,
                held,
                lambda reason, elapsed_s: NashSolution.unusable(
                    self.n, N_U, self.m_a, reason, cold_start=start is None, elapsed_s=elapsed_s
                ),
                t0,
            )
        return online.finish(sol, held, t0)

    def _solve(self, online: OnlineNash, x_n, start, iterations, deadline, eps, t0) -> NashSolution:
        raise NotImplementedError

    def _result(self, status: int, cold: bool, t0: float) -> NashSolution:
        """The finished solve in the Nash buffer as a NashSolution (copies: the buffer moves on), held as the
        pair the buffer now has."""
        b = self.nb
        ist = b.ist.tolist()
        P = b.P.copy()
        sol = _solution(
            P[0],
            P[1],
            self._Ku.copy(),
            self._Ka.copy(),
            ist[_kn.IST_ITERATIONS],
            ist[_kn.IST_NEWTON_STEPS],
            status == _kn.CONVERGED,
            cold,
            float(b.fst[_kn.FST_MAX_REAL_EIG]),
            _kn.STATUS_NAMES[status],
            ist[_kn.IST_REJECTED],
            time.perf_counter() - t0,
            bool(self._finite[0]),
        )
        self._in_buffer = (sol.Pu, sol.Pa)
        return sol

    def _run_paused(self, status: int, deadline, iterations: int, resume, finish) -> int:
        """The kernel paused (after each iterate with a deadline, or at max_iter): resume it until it ends,
        or end it here at the deadline or the iteration cap; the final status."""
        ist = self.nb.ist
        while status == _kn.RUNNING:
            if deadline is not None and time.perf_counter() > deadline:
                ist[_kn.IST_STATUS] = status = _kn.DEADLINE
            elif ist[_kn.IST_ITERATIONS] >= iterations:
                ist[_kn.IST_STATUS] = status = _kn.MAX_ITER
            else:
                status = resume()
                continue
            finish()
        return status

    def _problem(self, A, Bu, Ba, Q, R, Ra) -> GameProblem:
        """A GameProblem of these dynamics: the weights are checked once, on the first; later ones share them."""
        if self._template is None:
            self._template = GameProblem(A, Bu, Ba, Q, Q, R, Ra)
            return self._template
        return self._template.with_dynamics(A, Bu, Ba)

    def _load_start(self, start) -> bool:
        """Put the start pair in the buffer's P (unless it is there already); False without a usable one."""
        held = self._in_buffer
        self._in_buffer = None  # the solve moves P
        if start is None:
            return False
        if held is not None and start[0] is held[0] and start[1] is held[1]:
            return True
        Pu, Pa = start
        n = self.n
        if Pu.shape != (n, n) or Pa.shape != (n, n) or not (np.isfinite(Pu).all() and np.isfinite(Pa).all()):
            return False
        self.nb.P[0], self.nb.P[1] = Pu, Pa
        return True


class CompiledGame(_OnlineSolve):
    """Buffers of one controller's game (its SDC model's kernel, the weights) and its compiled solve."""

    n = N

    def __init__(self, sdc, Q: np.ndarray, R: np.ndarray, Ra: np.ndarray):
        self.sdc = sdc
        self.kernel = sdc.kernel
        self.m_a = m_a = sdc.m_a
        self.nb = _kn.Buffers(N, extra=_kg.extra_size(m_a))
        self.nb.Q[0] = self.nb.Q[1] = np.asarray(Q, dtype=float)
        e = self.nb.extra
        e[:N_U] = np.diag(np.asarray(R, dtype=float))
        e[N_U : N_U + m_a] = np.asarray(Ra, dtype=float)
        o_ku = N_U + m_a + (N_U + m_a) * N
        self._Ku = e[o_ku : o_ku + N_U * N].reshape(N_U, N)
        self._Ka = e[o_ku + N_U * N : o_ku + (N_U + m_a) * N].reshape(m_a, N)
        self._finite = e[o_ku + (N_U + m_a) * N :]
        self._in_buffer: tuple[np.ndarray, np.ndarray] | None = None  # the (P_u, P_a) objects the buffer's P holds now
        self._template: GameProblem | None = None
        self._Q, self._R, self._Ra = Q, R, Ra
        k, b = self.kernel, self.nb
        x0 = np.ones(N)
        self._loading: Preload | None = Preload(
            (_kg.step, (k.net, k.lay, x0, k.work, b.fb, b.ib, 1, 1, True, 1e-5, False, 1e-2, 4)),
            (_kg.cold, (b.fb, b.ib, m_a, 1, 1, 1e-5, False, 1e-2, 4)),
            (_kg.resume, (b.fb, b.ib, m_a)),
            (_kg.finish, (b.fb, b.ib, m_a)),
        )

    def problem(self) -> GameProblem:
        """The last step's game as a GameProblem (for the cold start's CAREs; weights checked once)."""
        k = self.kernel
        A, Bu, Ba = k.A.copy(), k.Bu.copy(), k.Ba.copy()
        return self._problem(A, Bu, Ba, self._Q, self._R, self._Ra)

    def _solve(self, online: OnlineNash, x_n, start, iterations, deadline, eps, t0) -> NashSolution:
        b, k = self.nb, self.kernel
        has_start = self._load_start(start)
        limit = 1 if deadline is not None else iterations
        settings = (eps, online.newton, online.newton_switch, online.newton_after)
        # without a start only the game is built here (no iterate); the cold start follows
        status = _kg.step(
            k.net,
            k.lay,
            x_n,
            k.work,
            b.fb,
            b.ib,
            iterations if has_start else 0,
            limit if has_start else 0,
            has_start,
            *settings,
        )
        cold = not has_start or status == _kn.NEED_COLD
        if cold:
            b.P[0], b.P[1] = auxiliary_start(self.problem())
            status = _kg.cold(b.fb, b.ib, self.m_a, iterations, limit, *settings)
        if status == _kn.RUNNING:
            m_a = self.m_a
            status = self._run_paused(
                status, deadline, iterations, lambda: _kg.resume(b.fb, b.ib, m_a), lambda: _kg.finish(b.fb, b.ib, m_a)
            )
        if status == _kn.SINGULAR:
            raise _solve_error()
        if self.sdc.mode == "paper":  # its span estimator reuses the features at x_n; manifold's does not
            self.sdc._last_xn, self.sdc._last_p = x_n, k.features.copy()
        return self._result(status, cold, t0)


class CompiledSpanGame(_OnlineSolve):
    """The span-state design's buffers (its SDC model's kernel, the weights, b_xi's map) and its compiled solve:
    the Nash game of :meth:`CsdreController._solve_span_game`, or with ``joint`` the joint Riccati equation of
    ``sdre_coop`` (:func:`~.sdre_coop.solve_joint_compiled`)."""

    n = _ks.NZ
    m_a = 1

    def __init__(self, sdc, Qz: np.ndarray, R: np.ndarray, r_v: float, slope: float | None, a1, joint: bool):
        self.sdc = sdc
        self.kernel = k = sdc.kernel
        self.joint = joint
        self.nb = b = _ks.buffers(Qz, np.diag(R), r_v, slope, a1)
        e = b.extra
        self._Ku = e[_ks.E_KU : _ks.E_KU + N_U * _ks.NZ].reshape(N_U, _ks.NZ)
        self._Ka = e[_ks.E_KA : _ks.E_KA + _ks.NZ].reshape(1, _ks.NZ)
        self._finite = e[_ks.E_FINITE : _ks.E_FINITE + 1]
        self._in_buffer = None
        self.command = _ks.command  # the command from the held gains (the controller calls it)
        self._template: GameProblem | None = None
        self._Qz, self._R, self._r_v = Qz, R, r_v
        x0 = np.ones(N)
        step = (
            (_ks.joint_step, (k.net, k.lay, x0, k.work, b.fb, b.ib, 1, 1, True, 1e-5))
            if joint
            else (_ks.step, (k.net, k.lay, x0, k.work, b.fb, b.ib, 1, 1, True, 1e-5, False, 1e-2, 4))
        )
        rest = (
            ((_ks.joint_resume, (b.fb, b.ib)), (_ks.joint_finish, (b.fb, b.ib)))
            if joint
            else (
                (_ks.cold, (b.fb, b.ib, 1, 1, 1e-5, False, 1e-2, 4)),
                (_ks.resume, (b.fb, b.ib)),
                (_ks.finish, (b.fb, b.ib)),
            )
        )
        g = np.zeros((N_U, _ks.NZ))
        self._loading = Preload(step, *rest, (_ks.command, (x0, g, g[:1], x0, x0[:2], 0.0)))

    def problem(self) -> GameProblem:
        """The last step's game z = [x; xi] as a GameProblem (for the cold start's CAREs; weights checked once)."""
        k, nz = self.kernel, _ks.NZ
        A = self.nb.A.copy()
        Bu = np.zeros((nz, N_U))
        Bu[:N] = k.Bu
        Ba = np.zeros((nz, 1))
        Ba[N, 0] = 1.0
        return self._problem(A, Bu, Ba, self._Qz, self._R, np.array([self._r_v]))

    def _solve(self, online: OnlineNash, x_n, start, iterations, deadline, eps, t0) -> NashSolution:
        b, k = self.nb, self.kernel
        has_start = self._load_start(start)
        limit = 1 if deadline is not None else iterations
        if self.joint:
            status = _ks.joint_step(k.net, k.lay, x_n, k.work, b.fb, b.ib, iterations, limit, has_start, eps)
            cold = status == _kn.NEED_COLD
            if cold:
                from .sdre_coop import _cold_start

                b.P[0] = _cold_start(self.problem())
                status = _ks.joint_resume(b.fb, b.ib)
            resume, finish = _ks.joint_resume, _ks.joint_finish
        else:
            settings = (eps, online.newton, online.newton_switch, online.newton_after)
            status = _ks.step(k.net, k.lay, x_n, k.work, b.fb, b.ib, iterations, limit, has_start, *settings)
            cold = status == _kn.NEED_COLD
            if cold:
                b.P[0], b.P[1] = auxiliary_start(self.problem())
                status = _ks.cold(b.fb, b.ib, iterations, limit, *settings)
            resume, finish = _ks.resume, _ks.finish
        if status == _kn.RUNNING:
            status = self._run_paused(
                status, deadline, iterations, lambda: resume(b.fb, b.ib), lambda: finish(b.fb, b.ib)
            )
        if status == _kn.SINGULAR:
            raise _solve_error()
        return self._result(status, cold, t0)
