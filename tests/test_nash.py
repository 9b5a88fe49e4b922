"""Coupled SDREs of the morphing game (paper eqs. A1-A5, Algorithms 2-3; DESIGN section 6).

Every check is a residual or an invariant computed here, independently of the
solver's own bookkeeping: the coupled equations in the paper's form, scipy's
Lyapunov and Riccati solvers, and a MINPACK root of the 30 unknowns.
"""

import time
from itertools import pairwise

import numpy as np
import pytest
from scipy.linalg import LinAlgError, solve_continuous_are, solve_continuous_lyapunov
from scipy.optimize import root

from autopilot.controllers.lqr import PAPER_Q, PAPER_R, lqr_gain
from autopilot.controllers.nash import (
    GameProblem,
    NashInputError,
    NashSolution,
    NashSolveError,
    OnlineNash,
    auxiliary_start,
    coupled_residuals,
    lyapunov_step,
    lyapunov_sym,
    solve_nash,
)
from morph_core.trim import linearize

# The game's weights (DESIGN section 7).
Q_GAME = np.diag([20.0, 2000.0, 700.0, 200.0, 2.0])
RU_GAME = np.diag([1500.0, 0.25])
TOL = 1e-8


@pytest.fixture(scope="module")
def lin(airframe):
    return linearize(airframe, 40.0, 5000.0, 0.2)


def regressor_ba(rng, n=5):
    """5 x 25 like the learned regressor Phi(x): I5 kron p^T, rows scaled by 0.1-10."""
    p = rng.uniform(0.1, 1.0, n) * rng.choice([-1.0, 1.0], n)
    return np.kron(np.eye(n), p[None, :]) * (10.0 ** rng.uniform(-1, 1, n))[:, None]


def aircraft_game(lin, seed=0, ra=100.0, **kw):
    rng = np.random.default_rng(seed)
    return GameProblem(lin.A, lin.B, regressor_ba(rng), Q_GAME, Q_GAME, RU_GAME, ra * np.eye(25), **kw)


def spd(rng, k):
    V, _ = np.linalg.qr(rng.standard_normal((k, k)))
    return V @ np.diag(rng.uniform(0.5, 2.0, k)) @ V.T


def random_game(seed, ma):
    """A random game, n = 5, m_u = 2; full (non-diagonal) R for m_a <= 3, diagonal R_a for 25."""
    rng = np.random.default_rng(seed)
    n = 5
    A = rng.standard_normal((n, n))
    Bu, Ba = rng.standard_normal((n, 2)), rng.standard_normal((n, ma))
    Cu, Ca = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    Ra = spd(rng, ma) if ma <= 3 else np.diag(rng.uniform(0.5, 2.0, ma))
    return GameProblem(A, Bu, Ba, Cu @ Cu.T / n + 0.1 * np.eye(n), Ca @ Ca.T / n + 0.1 * np.eye(n), spd(rng, 2), Ra)


RANDOM_CASES = [(seed, ma) for ma in (1, 3, 25) for seed in range(4)]


def paper_residuals(pr, Pu, Pa):
    """A1, A2 in the paper's form with S built from scratch; relative to the terms' sizes."""
    Su = pr.Bu @ np.linalg.solve(pr.Ru, pr.Bu.T)
    Sa = pr.Ba @ np.linalg.solve(pr.Ra, pr.Ba.T)
    out = []
    for P, S, Q, A_other in ((Pu, Su, pr.Qu, pr.A - Sa @ Pa), (Pa, Sa, pr.Qa, pr.A - Su @ Pu)):
        sym = P @ A_other + A_other.T @ P
        PSP = P @ S @ P
        out.append(np.linalg.norm(sym - PSP + Q) / (np.linalg.norm(sym) + np.linalg.norm(PSP) + np.linalg.norm(Q)))
    return out


def max_real_eig(M):
    return np.linalg.eigvals(M).real.max()


def rel(X, Y):
    return np.linalg.norm(X - Y) / np.linalg.norm(Y)


def iterates(pr, start=None, **kw):
    """The start and every iterate of a solve, through the solver's callback."""
    seq = [tuple(auxiliary_start(pr)) if start is None else start]
    sol = solve_nash(pr, start, callback=lambda i, Pu, Pa, kind: seq.append((Pu.copy(), Pa.copy())), **kw)
    return sol, seq


# --------------------------------------------------------------------------- Lyapunov in symmetric unknowns


@pytest.mark.parametrize("n", [1, 2, 5, 7])
def test_lyapunov_sym_matches_scipy_for_several_right_hand_sides(n):
    rng = np.random.default_rng(n)
    Ac = rng.standard_normal((n, n)) - (np.abs(np.linalg.eigvals(rng.standard_normal((n, n)))).max() + 1) * np.eye(n)
    Ys = [X @ X.T + np.eye(n) for X in rng.standard_normal((3, n, n))]
    Ps = lyapunov_sym(Ac, Ys)
    assert Ps.shape == (3, n, n)
    for P, Y in zip(Ps, Ys):
        ref = solve_continuous_lyapunov(Ac.T, -Y)
        assert rel(P, ref) < 1e-10
        assert np.linalg.norm(Ac.T @ P + P @ Ac + Y) / np.linalg.norm(Y) < 1e-10
        assert np.array_equal(P, P.T)
    assert rel(lyapunov_sym(Ac, Ys[1]), Ps[1]) < 1e-14  # one matrix in, one out


def test_lyapunov_sym_on_the_aircraft_closed_loop(lin):
    pr = aircraft_game(lin)
    Pu0, Pa0 = auxiliary_start(pr)
    Ac = pr.closed_loop(Pu0, Pa0)
    Y = np.stack([Pu0 @ pr.Su @ Pu0 + pr.Qu, Pa0 @ pr.Sa @ Pa0 + pr.Qa])
    for P, Yk in zip(lyapunov_sym(Ac, Y), Y):
        assert rel(P, solve_continuous_lyapunov(Ac.T, -Yk)) < 1e-9
        assert np.linalg.norm(Ac.T @ P + P @ Ac + Yk) / np.linalg.norm(Yk) < TOL


def test_lyapunov_sym_singular_and_misshapen():
    with pytest.raises(NashSolveError, match="singular"):
        lyapunov_sym(np.diag([1.0, -1.0]), np.eye(2))  # eigenvalues sum to zero
    with pytest.raises(NashInputError):
        lyapunov_sym(np.eye(3), np.eye(2))


# --------------------------------------------------------------------------- problem and input checks


def test_derived_matrices_for_full_diagonal_and_vector_weights(lin):
    rng = np.random.default_rng(3)
    Ba = rng.standard_normal((5, 3))
    for Ra in (spd(rng, 3), np.diag([1.0, 2.0, 4.0]), np.array([1.0, 2.0, 4.0])):
        pr = GameProblem(lin.A, lin.B, Ba, Q_GAME, Q_GAME, RU_GAME, Ra)
        R = Ra if Ra.ndim == 2 else np.diag(Ra)
        assert rel(pr.Sa, Ba @ np.linalg.inv(R) @ Ba.T) < 1e-12
        assert rel(pr.Su, lin.B @ np.linalg.inv(RU_GAME) @ lin.B.T) < 1e-12
        assert pr.Ra.shape == (3, 3)


def _bad_inputs():
    ok = dict(
        A=np.diag([-1.0, -2.0, -3.0]),
        Bu=np.ones((3, 2)),
        Ba=np.ones((3, 1)),
        Qu=np.eye(3),
        Qa=np.eye(3),
        Ru=np.eye(2),
        Ra=np.eye(1),
    )
    asym = np.eye(3)
    asym[0, 1] = 0.5
    nan_a = ok["A"].copy()
    nan_a[1, 2] = np.nan
    cases = {
        "A not square": ("A", dict(A=np.ones((3, 2)))),
        "Bu rows": ("Bu", dict(Bu=np.ones((2, 2)))),
        "Ba 1-D": ("Ba", dict(Ba=np.ones(3))),
        "Qu shape": ("Qu", dict(Qu=np.eye(2))),
        "Ru shape": ("Ru", dict(Ru=np.eye(3))),
        "Ra shape": ("Ra", dict(Ra=np.eye(2))),
        "Qa asymmetric": ("Qa", dict(Qa=asym)),
        "Ru asymmetric": ("Ru", dict(Ru=np.array([[1.0, 0.5], [0.0, 1.0]]))),
        "A NaN": ("A", dict(A=nan_a)),
        "Ba inf": ("Ba", dict(Ba=np.full((3, 1), np.inf))),
        "Qu not PSD": ("Qu", dict(Qu=np.diag([1.0, 1.0, -1e-3]))),
        "Ru indefinite": ("Ru", dict(Ru=np.array([[1.0, 2.0], [2.0, 1.0]]))),
        "Ru zero on diagonal": ("Ru", dict(Ru=np.array([1.0, 0.0]))),
        "Ra negative": ("Ra", dict(Ra=np.array([[-1.0]]))),
    }
    return ok, cases


@pytest.mark.parametrize("case", list(_bad_inputs()[1]))
def test_bad_input_raises_naming_the_matrix(case):
    ok, cases = _bad_inputs()
    name, change = cases[case]
    GameProblem(**ok)  # the unmodified problem is fine
    with pytest.raises(NashInputError, match=name):
        GameProblem(**{**ok, **change})


def test_shapes_are_checked_even_without_value_checks():
    ok = _bad_inputs()[0]
    GameProblem(**{**ok, "Qu": np.diag([1.0, 1.0, -1.0])}, check=False)  # values skipped...
    with pytest.raises(NashInputError, match="Bu"):
        GameProblem(**{**ok, "Bu": np.ones((4, 2))}, check=False)  # ...shapes not


def test_solver_settings_are_checked(lin):
    with pytest.raises(NashInputError):
        solve_nash(aircraft_game(lin), eps=0.0)
    with pytest.raises(NashInputError):
        OnlineNash().solve(aircraft_game(lin), time_budget_s=-1.0)
    with pytest.raises(NashInputError):
        OnlineNash().solve("not a problem", time_budget_s=1.0)


# --------------------------------------------------------------------------- start and solution


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auxiliary_start_solves_A3_and_A4(lin, seed):
    pr = aircraft_game(lin, seed)
    Pu0, Pa0 = auxiliary_start(pr)
    Su, Sa = pr.Su, pr.Sa
    # A3: sym(P A) - P S_u P + Q_u = 0; A4: the same for a against A - S_u P_u0.
    r3 = pr.A.T @ Pu0 + Pu0 @ pr.A - Pu0 @ Su @ Pu0 + pr.Qu
    Au = pr.A - Su @ Pu0
    r4 = Au.T @ Pa0 + Pa0 @ Au - Pa0 @ Sa @ Pa0 + pr.Qa
    assert np.linalg.norm(r3) / (2 * np.linalg.norm(pr.A.T @ Pu0) + np.linalg.norm(pr.Qu)) < TOL
    assert np.linalg.norm(r4) / (2 * np.linalg.norm(Au.T @ Pa0) + np.linalg.norm(pr.Qa)) < TOL
    assert max_real_eig(Au) < 0
    assert max_real_eig(pr.closed_loop(Pu0, Pa0)) < 0


def test_coupled_residuals_agree_with_the_paper_form_away_from_the_solution(lin):
    pr = aircraft_game(lin, 1)
    Pu0, Pa0 = auxiliary_start(pr)  # not a Nash pair: O(1) residuals
    ours, ref = coupled_residuals(pr, Pu0, Pa0), paper_residuals(pr, Pu0, Pa0)
    assert ref[0] > 1e-3
    assert ours == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_aircraft_pair_satisfies_A1_A2_and_stabilizes(lin, seed):
    pr = aircraft_game(lin, seed)
    sol = solve_nash(pr)
    assert sol.usable and sol.cold_start
    assert max(paper_residuals(pr, sol.Pu, sol.Pa)) < TOL
    assert max(sol.residual_u, sol.residual_a) < TOL
    assert max_real_eig(pr.A - pr.Bu @ sol.Ku - pr.Ba @ sol.Ka) < 0  # through the gains
    assert sol.max_real_eig == pytest.approx(max_real_eig(pr.closed_loop(sol.Pu, sol.Pa)), rel=1e-9)
    assert np.allclose(sol.Ku, np.linalg.solve(pr.Ru, pr.Bu.T @ sol.Pu), rtol=1e-12, atol=0)
    assert np.min(np.linalg.eigvalsh(sol.Pu)) > 0 and np.min(np.linalg.eigvalsh(sol.Pa)) > 0


@pytest.mark.parametrize("seed,ma", RANDOM_CASES)
def test_random_pair_satisfies_A1_A2_and_stabilizes(seed, ma):
    pr = random_game(seed, ma)
    sol = solve_nash(pr)
    assert sol.usable, sol.status
    assert max(paper_residuals(pr, sol.Pu, sol.Pa)) < TOL
    assert max_real_eig(pr.closed_loop(sol.Pu, sol.Pa)) < 0


def _brute_force_pair(pr):
    """MINPACK hybrid root of A1-A2 in the 2 x n(n+1)/2 unknowns, finite-difference Jacobian,
    started from each player's own CARE (neither the auxiliary start nor the solver's path)."""
    n = pr.n
    iu = np.triu_indices(n)
    start = [solve_continuous_are(pr.A, pr.Bu, pr.Qu, pr.Ru), solve_continuous_are(pr.A, pr.Ba, pr.Qa, pr.Ra)]
    scale = np.concatenate([np.full(len(iu[0]), np.abs(P).max()) for P in start])

    def unpack(z):
        out = []
        for k in range(2):
            P = np.zeros((n, n))
            P[iu] = z[k * len(iu[0]) : (k + 1) * len(iu[0])]
            out.append(P + np.triu(P, 1).T)
        return out

    def fun(z):
        Pu, Pa = unpack(z * scale)
        Su, Sa = pr.Bu @ np.linalg.solve(pr.Ru, pr.Bu.T), pr.Ba @ np.linalg.solve(pr.Ra, pr.Ba.T)
        Au, Aa = pr.A - Sa @ Pa, pr.A - Su @ Pu
        Fu = Pu @ Au + Au.T @ Pu - Pu @ Su @ Pu + pr.Qu
        Fa = Pa @ Aa + Aa.T @ Pa - Pa @ Sa @ Pa + pr.Qa
        return np.concatenate([Fu[iu] / np.linalg.norm(pr.Qu), Fa[iu] / np.linalg.norm(pr.Qa)])

    r = root(fun, np.concatenate([P[iu] for P in start]) / scale, method="hybr", options=dict(xtol=1e-13, maxfev=20000))
    assert np.abs(r.fun).max() < 1e-11, r.message  # MINPACK may stop on xtol at the root
    return unpack(r.x * scale)


@pytest.mark.parametrize(
    "make",
    [
        lambda lin: aircraft_game(lin, 0),
        lambda lin: aircraft_game(lin, 3),
        lambda lin: random_game(0, 1),
        lambda lin: random_game(1, 3),
        lambda lin: random_game(2, 25),
    ],
)
def test_iterations_match_a_brute_force_root(lin, make):
    pr = make(lin)
    Pu_ref, Pa_ref = _brute_force_pair(pr)
    assert max_real_eig(pr.closed_loop(Pu_ref, Pa_ref)) < 0  # the same, stabilizing branch
    for newton in (False, True):
        sol = solve_nash(pr, newton=newton)
        assert sol.usable
        assert rel(sol.Pu, Pu_ref) < 1e-7 and rel(sol.Pa, Pa_ref) < 1e-7


def test_newton_on_and_off_reach_the_same_pair_newton_in_fewer_iterations(lin):
    newton_used = 0
    for pr in [aircraft_game(lin, s) for s in range(3)] + [random_game(s, ma) for s, ma in RANDOM_CASES[::3]]:
        on, off = solve_nash(pr, newton=True), solve_nash(pr, newton=False)
        assert on.usable and off.usable
        assert off.newton_steps == 0
        assert rel(on.Pu, off.Pu) < 1e-8 and rel(on.Pa, off.Pa) < 1e-8
        assert on.iterations <= off.iterations
        newton_used += on.newton_steps > 0
    assert newton_used >= 3


def test_newton_from_the_cold_start_is_kept_on_the_stabilizing_branch():
    """Newton tried from the very first iterate: on this problem plain Newton leaves the
    stabilizing branch (A_c ends with an eigenvalue near +75 1/s); the residual and Hurwitz
    tests must reject those steps and the sweeps must take it to the same pair as without Newton."""
    pr = random_game(8, 25)
    ref = solve_nash(pr, newton=False)
    sol = solve_nash(pr, newton_switch=1e9, newton_after=0)
    assert sol.usable and sol.newton_rejected >= 1 and sol.newton_steps >= 1
    assert rel(sol.Pu, ref.Pu) < 1e-7 and rel(sol.Pa, ref.Pa) < 1e-7


def test_deadline_stops_after_one_iterate_and_is_not_usable(lin):
    sol = solve_nash(aircraft_game(lin), deadline=time.perf_counter() - 1.0)
    assert sol.iterations == 1 and sol.status == "deadline"
    assert not sol.converged and not sol.usable
    short = solve_nash(aircraft_game(lin), max_iter=2)
    assert short.status == "max_iter" and not short.usable


# --------------------------------------------------------------------------- Lemma 1 (monotone iterates)


def _loewner_decrease(seq, k):
    """min over steps of the smallest eigenvalue of P^(i) - P^(i+1), relative to ||P^(i)||."""
    return min(np.linalg.eigvalsh(a[k] - b[k]).min() / np.linalg.norm(a[k]) for a, b in pairwise(seq))


def _policy_cost(A, B, Q, R, K):
    """P of the gain K: (A - BK)^T P + P (A - BK) + Q + K^T R K = 0."""
    Acl = A - B @ K
    P = solve_continuous_lyapunov(Acl.T, -(Q + K.T @ R @ K))
    return 0.5 * (P + P.T)


def test_single_player_iterations_decrease_monotonically(lin):
    """Lemma 1 where theory guarantees it: with Q_a = 0 and P_a^(0) = 0 the morphing player stays
    at P_a = 0 and the sweep for P_u is Kleinman's Newton iteration. Started from the cost of a
    stabilizing gain (here the paper's fixed-span LQR gain, suboptimal for the game's weights),
    Kleinman's iterates satisfy P^(i+1) <= P^(i) in the Loewner order, converging to the CARE."""
    pr = GameProblem(
        lin.A, lin.B, regressor_ba(np.random.default_rng(0)), Q_GAME, np.zeros((5, 5)), RU_GAME, 100 * np.eye(25)
    )
    K0 = lqr_gain(lin.A, lin.B, np.diag(PAPER_Q), np.diag(PAPER_R))
    Pu0 = _policy_cost(lin.A, lin.B, Q_GAME, RU_GAME, K0)
    sol, seq = iterates(pr, (Pu0, np.zeros((5, 5))), newton=False)
    assert sol.usable and not sol.cold_start and len(seq) > 4
    assert all(not Pa.any() for _, Pa in seq)
    assert _loewner_decrease(seq, 0) >= -1e-10
    assert np.linalg.eigvalsh(Pu0 - sol.Pu).max() > 1e-3 * np.linalg.norm(Pu0)  # it did move
    assert rel(sol.Pu, solve_continuous_are(lin.A, lin.B, Q_GAME, RU_GAME)) < 1e-8


def test_decoupled_players_iterations_decrease_monotonically():
    """Lemma 1 for two players whose blocks do not interact (A block diagonal, each player drives
    and weighs only its own block): then P_u S_a = 0 = P_a S_u, the cross terms of the sweep
    vanish and each player runs Kleinman's iteration on its block, monotone from policy costs.
    (Weak coupling alone is not enough: see the next test.)"""
    rng = np.random.default_rng(7)
    A1, A2 = rng.standard_normal((3, 3)), rng.standard_normal((2, 2))
    B1, B2 = rng.standard_normal((3, 2)), rng.standard_normal((2, 3))
    A = np.zeros((5, 5))
    A[:3, :3], A[3:, 3:] = A1, A2
    Bu, Ba = np.vstack([B1, np.zeros((2, 2))]), np.vstack([np.zeros((3, 3)), B2])
    Qu, Qa = np.diag([1.0, 2.0, 3.0, 0.0, 0.0]), np.diag([0.0, 0.0, 0.0, 1.0, 5.0])
    Ru, Ra = np.diag([1.0, 2.0]), np.diag([1.0, 0.5, 2.0])
    pr = GameProblem(A, Bu, Ba, Qu, Qa, Ru, Ra)
    starts = []
    for Ak, Bk, Qk, Rk in ((A1, B1, Qu[:3, :3], Ru), (A2, B2, Qa[3:, 3:], Ra)):
        K = lqr_gain(Ak, Bk, 30 * np.eye(len(Ak)), 0.1 * Rk)  # stabilizing, suboptimal
        starts.append(_policy_cost(Ak, Bk, Qk, Rk, K))
    Pu0, Pa0 = np.zeros((5, 5)), np.zeros((5, 5))
    Pu0[:3, :3], Pa0[3:, 3:] = starts
    sol, seq = iterates(pr, (Pu0, Pa0), newton=False)
    assert sol.usable and not sol.cold_start
    for k, P0, P in ((0, Pu0, sol.Pu), (1, Pa0, sol.Pa)):
        assert _loewner_decrease(seq, k) >= -1e-10
        assert np.linalg.eigvalsh(P0 - P).max() > 1e-3 * np.linalg.norm(P0)
    assert max(paper_residuals(pr, sol.Pu, sol.Pa)) < TOL


def test_sweep_increments_obey_the_identity_behind_lemma_1(lin):
    """For the sweep, with dU_i = P_u^(i) - P_u^(i-1), dA_i = P_a^(i) - P_a^(i-1) and A_c = A_c^(i):
        sym((P_u^(i+1) - P_u^(i)) A_c) = dU_i S_u dU_i + sym(P_u^(i) S_a dA_i)
    and the same with u and a swapped. The first term alone would give P^(i+1) <= P^(i) (Lemma 1);
    the cross term is first order in the other player's step and of either sign, so the iterates
    need not be monotone in a coupled game. On this aircraft problem they are not (measured; not
    asserted): P^(i+1) - P^(i) is indefinite at nearly every step. The identity itself must hold
    exactly for the iterates the solver produces."""
    pr = aircraft_game(lin, 0)
    sol, seq = iterates(pr, newton=False)
    assert sol.usable and len(seq) > 6
    S = {0: pr.Su, 1: pr.Sa}
    for i in range(1, len(seq) - 1):
        Ac = pr.closed_loop(*seq[i])
        for k in (0, 1):
            d_next = seq[i + 1][k] - seq[i][k]
            d_own, d_other = seq[i][k] - seq[i - 1][k], seq[i][1 - k] - seq[i - 1][1 - k]
            cross = seq[i][k] @ S[1 - k] @ d_other
            lhs = d_next @ Ac + Ac.T @ d_next
            rhs = d_own @ S[k] @ d_own + cross + cross.T
            assert np.linalg.norm(lhs - rhs) <= 1e-10 * np.linalg.norm(Ac) * np.linalg.norm(seq[i][k])


def test_lyapunov_step_is_one_sweep_of_algorithm_2(lin):
    pr = aircraft_game(lin, 2)
    Pu0, Pa0 = auxiliary_start(pr)
    Pu1, Pa1 = lyapunov_step(pr, Pu0, Pa0)
    Ac = pr.closed_loop(Pu0, Pa0)
    for P1, P0, S, Q in ((Pu1, Pu0, pr.Su, pr.Qu), (Pa1, Pa0, pr.Sa, pr.Qa)):
        Y = P0 @ S @ P0 + Q
        assert np.linalg.norm(P1 @ Ac + Ac.T @ P1 + Y) / np.linalg.norm(Y) < 1e-10
    assert rel(Pa1, Pa0) < 1e-10  # A4 makes the first sweep leave P_a where it is


# --------------------------------------------------------------------------- Algorithm 3 (online)


def _perturbed(pr, seed, scale):
    rng = np.random.default_rng(seed)
    return GameProblem(
        pr.A * (1 + scale * rng.standard_normal(pr.A.shape)), pr.Bu, pr.Ba, pr.Qu, pr.Qa, pr.Ru, pr.Ra, check=False
    )


def test_warm_start_after_a_small_change_takes_fewer_iterations(lin):
    online = OnlineNash()
    pr = aircraft_game(lin, 0)
    first = online.solve(pr, time_budget_s=None)
    assert first.usable and first.cold_start
    second = online.solve(_perturbed(pr, 1, 1e-3), time_budget_s=None)
    assert second.usable and not second.cold_start
    assert second.iterations < first.iterations
    assert max(paper_residuals(_perturbed(pr, 1, 1e-3), second.Pu, second.Pa)) < TOL
    assert online.counters["cold_starts"] == 1 and online.counters["cold_restarts"] == 0
    assert online.stats()["iterations_max"] == first.iterations


def test_warm_start_that_no_longer_stabilizes_falls_back_to_a_cold_start(lin):
    pr = aircraft_game(lin, 0)
    sol = solve_nash(pr)
    shifted = GameProblem(pr.A + 2.0 * np.eye(5), pr.Bu, pr.Ba, pr.Qu, pr.Qa, pr.Ru, pr.Ra)
    assert max_real_eig(shifted.closed_loop(sol.Pu, sol.Pa)) > 0
    again = solve_nash(shifted, (sol.Pu, sol.Pa))
    assert again.cold_start and again.usable
    online = OnlineNash()
    online.solve(pr, None)
    online.solve(shifted, None)
    assert online.counters["cold_starts"] == 2 and online.counters["cold_restarts"] == 1


def test_nan_past_the_checks_is_counted_and_never_raises(lin):
    online = OnlineNash()
    good = online.solve(aircraft_game(lin), time_budget_s=None)
    A = lin.A.copy()
    A[1, 1] = np.nan
    bad = GameProblem(A, lin.B, aircraft_game(lin).Ba, Q_GAME, Q_GAME, RU_GAME, 100 * np.eye(25), check=False)
    sol = online.solve(bad, time_budget_s=None)
    assert not sol.usable and not sol.finite and sol.status.startswith("error")
    assert online.counters["exceptions"] == 1 and online.counters["usable"] == 1
    assert online.last is good  # the held pair is kept


def _fake_solution(pr, *, nan=False, eig=-1.0):
    P = np.full((pr.n, pr.n), np.nan) if nan else np.eye(pr.n)
    return NashSolution(P, P, pr.gain_u @ P, pr.gain_a @ P, 3, 0, True, False, 0.0, 0.0, eig)


@pytest.mark.parametrize("exc", [LinAlgError("boom"), NashSolveError("boom"), FloatingPointError("boom")])
def test_injected_solver_exception_gives_an_unusable_counted_result(lin, exc):
    def raising(problem, start, **kw):
        raise exc

    online = OnlineNash(solver=raising)
    sol = online.solve(aircraft_game(lin), time_budget_s=1e-3)
    assert not sol.usable and not sol.finite
    assert online.counters["exceptions"] == 1 and online.last is None
    assert "boom" in online.last_error


def test_injected_non_finite_or_unstable_result_is_never_usable(lin):
    pr = aircraft_game(lin)
    starts = []
    results = iter(
        [solve_nash(pr), _fake_solution(pr, nan=True), _fake_solution(pr, eig=0.5), _fake_solution(pr, nan=True)]
    )

    def scripted(problem, start, **kw):
        starts.append(start)
        return next(results)

    online = OnlineNash(solver=scripted)
    good = online.solve(pr, None)
    assert good.usable
    nan_sol = online.solve(pr, None)
    assert nan_sol.converged and not nan_sol.usable  # converged flag alone is not enough
    unstable = online.solve(pr, None)
    assert not unstable.usable
    online.solve(pr, None)
    c = online.counters
    assert (c["solves"], c["usable"], c["non_finite"], c["not_stabilizing"]) == (4, 1, 2, 1)
    assert online.last is good
    assert starts[0] is None and all(s[0] is good.Pu for s in starts[1:])  # warm from the last good pair


def test_time_budget_overrun_is_counted_not_converged(lin):
    online = OnlineNash()
    pr = aircraft_game(lin, 0)
    good = online.solve(pr, None)
    sol = online.solve(_perturbed(pr, 2, 0.05), time_budget_s=1e-9)
    assert sol.status == "deadline" and not sol.usable and not sol.cold_start
    assert online.counters["not_converged"] == 1 and online.last is good
    online.reset()
    assert online.last is None and online.counters["solves"] == 0


def test_a_cold_start_gets_its_own_budget(lin):
    """A warm step's budget would cut a cold start's two CAREs short, forever."""
    pr = aircraft_game(lin)
    generous = OnlineNash(cold_budget_s=3600.0)  # no deadline a loaded machine could miss
    assert generous.solve(pr, time_budget_s=1e-6).usable
    assert generous.counters["cold_starts"] == 1
    starved = OnlineNash(cold_budget_s=1e-6)
    first = starved.solve(pr, time_budget_s=1e-6)
    assert not first.usable and first.status == "deadline"


def test_an_unfinished_stabilizing_iterate_seeds_the_next_solve_but_is_never_used(lin):
    pr = aircraft_game(lin)
    online = OnlineNash(cold_budget_s=1e-6)
    first = online.solve(pr, time_budget_s=1e-6)  # stopped after one iterate
    assert not first.usable and first.stabilizing and online.last is None
    assert online.seed is not None
    for _ in range(200):
        sol = online.solve(pr, time_budget_s=1e-6)
        assert not sol.cold_start, "the seed was not used as the start"
        if sol.usable:
            break
    assert sol.usable and online.seed is None and online.last is sol
    assert online.counters["cold_starts"] == 1


def test_with_dynamics_equals_a_fresh_problem(lin):
    pr = aircraft_game(lin)
    rng = np.random.default_rng(3)
    A2, Bu2, Ba2 = lin.A * 1.01, lin.B * 0.99, regressor_ba(rng)
    fresh = GameProblem(A2, Bu2, Ba2, Q_GAME, Q_GAME, RU_GAME, 100.0 * np.eye(25))
    swapped = pr.with_dynamics(A2, Bu2, Ba2)
    for name in ("A", "Bu", "Ba", "S", "S_cross", "Q", "gain_u", "gain_a"):
        assert np.array_equal(getattr(fresh, name), getattr(swapped, name)), name
    assert np.array_equal(pr.A, lin.A), "the template must not change"
    with pytest.raises(NashInputError, match="shapes"):
        pr.with_dynamics(A2, Bu2, Ba2[:, :3])
