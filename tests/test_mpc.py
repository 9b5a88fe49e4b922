"""The MPC (docs/mpc.md): its prediction model against the learned model's own functions, the hold's
discretization against the matrix exponential, the plan against every constraint and the QP's KKT
conditions, lockstep determinism, the iteration and time budgets, and every fallback.

Controllers here run as in lockstep (the default): a verdict never depends on the machine's speed. The one
real-time budget used is a nanosecond, which no solve meets on any machine.
"""

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import ControllerContext, FlightTarget, build
from autopilot.controllers.mpc import COLD_PASSES, MpcController, MpcSettings
from autopilot.controllers.mpc_model import LearnedDynamics, zoh
from autopilot.controllers.mpc_qp import N_U, N_X, NO_TIME_LIMIT
from autopilot.learned_trim import _gu_jacobian, learned_linearize
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.params import CONTROLLERS, SPECS, ParamStore
from autopilot.trim_cache import TrimCache
from morph_core.airframe import load_airframe
from morph_core.errors import ConfigurationError
from morph_core.longitudinal import control_matrix

TARGET = FlightTarget(40.0, 5000.0)
X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper's x_n(0): throttle and elevator saturate
GAME_Q = (20.0, 2000.0, 700.0, 200.0, 2.0)


@pytest.fixture(scope="module")
def airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


def mpc(airframe, model, **values) -> MpcController:
    p = ParamStore(None)
    p.set("CTRL_TYPE", CONTROLLERS.index("mpc"))
    for k, v in values.items():
        p.set(k, v)
    ctl = build("mpc", ControllerContext.from_params(p.get, TrimCache(airframe), model))
    assert isinstance(ctl, MpcController)
    return ctl


def _cmd(ctl, x):
    c = ctl.command(x)
    return c.elevator_rad, c.throttle_pct, c.xi


# --------------------------------------------------------------------------- the prediction model


def test_batched_model_is_the_learned_model_with_the_known_g(airframe, model):
    rng = np.random.default_rng(3)
    X = np.array([40.0, 0.12, 0.12, 0.0, 5000.0]) + rng.normal(size=(12, 5)) * [4, 0.05, 0.05, 0.1, 50]
    U = np.column_stack([rng.uniform(-0.6, 0.2, 12), rng.uniform(0, 100, 12), rng.uniform(0, 1, 12)])
    F, A, B = LearnedDynamics(model, airframe).evaluate(X, U)
    for k in range(len(X)):
        x, u, xi = X[k], U[k, :2], U[k, 2]
        g = np.array(control_matrix(airframe, x))
        scale = 1.0 + np.abs(F[k])
        assert np.all(np.abs(F[k] - (model.drift(x, xi) + g @ u)) < 1e-12 * scale)
        A_ref = model.drift_jacobian(x, xi) + _gu_jacobian(airframe, x, u)
        assert np.allclose(A[k], A_ref, rtol=1e-10, atol=1e-12)
        assert np.allclose(B[k, :, :2], g, rtol=1e-12, atol=0)
        assert np.allclose(B[k, :, 2], model.drift_span_derivative(x, xi), rtol=1e-10, atol=1e-14)


def test_at_the_trim_the_model_is_the_learned_linearization(airframe, model):
    lin = learned_linearize(model, airframe, 40.0, 5000.0, 0.2)
    F, A, B = LearnedDynamics(model, airframe).evaluate(np.array([lin.trim.state]), np.array([[*lin.trim.inputs, 0.2]]))
    assert np.max(np.abs(F)) < 1e-9  # the learned trim's own residual tolerance
    assert np.allclose(A[0], lin.A, rtol=1e-12, atol=1e-14)
    assert np.allclose(B[0], np.hstack([lin.B, lin.B_xi]), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("dt_s", [0.01, 0.1, 0.3, 1.0])
def test_hold_discretization_is_the_matrix_exponential(airframe, model, dt_s):
    lin = learned_linearize(model, airframe, 40.0, 5000.0, 0.2)
    rng = np.random.default_rng(1)
    A = np.stack([lin.A, lin.A + 0.3 * rng.normal(size=(5, 5))])
    B = np.stack([np.hstack([lin.B, lin.B_xi])] * 2)
    F = rng.normal(size=(2, 5))
    Phi, Gamma, GB = zoh(A, B, dt_s)
    for k in range(2):
        M = np.zeros((9, 9))
        M[:5, :5], M[:5, 5:8], M[:5, 8] = A[k], B[k], F[k]
        E = expm(M * dt_s)  # Van Loan: [[Phi, Gamma B, Gamma F], [0, I]]
        assert np.allclose(Phi[k], E[:5, :5], rtol=0, atol=1e-11)
        assert np.allclose(GB[k], E[:5, 5:8], rtol=1e-10, atol=1e-12)
        assert np.allclose(Gamma[k] @ F[k], E[:5, 8], rtol=1e-10, atol=1e-13)


# --------------------------------------------------------------------------- the plan


def test_plan_meets_every_travel_and_rate_limit_and_the_rates_bind(airframe, model):
    # at the trim, then suddenly at x_n(0) with a slow throttle: the plan wants it moving as fast as it may
    ctl = mpc(airframe, model, MPC_EPS=1e-6, MPC_THR_RATE=10.0, MPC_MAX_ITER=10000)
    ctl.set_target(TARGET)
    u_prev = np.array(_cmd(ctl, ctl.x_e))
    assert np.allclose(u_prev, ctl.u_e, atol=1e-9)
    for _ in range(3):
        for _ in range(ctl.settings.substeps):
            cmd = np.array(_cmd(ctl, X0))
        plan = ctl._plan
        assert plan is not None and ctl.fallbacks == {"last_good": 0, "lqr": 0, "non_finite_command": 0}
        lo, hi, rate = ctl._bounds()
        U = plan.U + ctl.u_e
        tol = 1e-5 * np.array([1.0, 100.0, 1.0])  # OSQP meets bounds to its tolerance (in its units)
        assert np.all(lo - tol <= U) and np.all(hi + tol >= U)
        steps = np.abs(np.diff(np.vstack([u_prev, U]), axis=0))
        assert np.all(steps <= rate + tol)
        assert np.sum(np.isclose(steps[:, 1], rate[1], rtol=1e-4)) >= 5  # the throttle's rate limit binds
        assert np.all(plan.S >= -1e-8)
        assert np.all(cmd >= lo) and np.all(cmd <= hi)  # the applied move: exactly within
        assert np.all(np.abs(cmd - u_prev) <= rate * (1 + 1e-12))
        u_prev = cmd


def test_qp_solution_satisfies_its_kkt_conditions(airframe, model):
    ctl = mpc(airframe, model, MPC_EPS=1e-7, MPC_MAX_ITER=10000)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    sol = ctl._plan
    assert sol is not None and sol.solved
    P, q, A, l, u = ctl.qp.data()
    z, y = sol.z, sol.y
    Az = A @ z
    proj = np.clip(Az, l, u)
    prim = np.max(np.abs(Az - proj))
    dual = np.max(np.abs(P @ z + q + A.T @ y))
    assert prim <= 1e-6 * max(1.0, np.max(np.abs(Az)))
    assert dual <= 1e-6 * max(1.0, np.max(np.abs(P @ z)), np.max(np.abs(A.T @ y)))
    # the program OSQP solved is this one: its objective at its own solution
    assert 0.5 * z @ (P @ z) + q @ z == pytest.approx(sol.objective, rel=1e-9)
    # complementarity: a multiplier only on a bound that is reached, with the bound's sign
    scale = 1e-5 * (1.0 + np.abs(Az))
    assert np.all(Az[y > 1e-6] >= u[y > 1e-6] - scale[y > 1e-6])
    assert np.all(Az[y < -1e-6] <= l[y < -1e-6] + scale[y < -1e-6])
    assert np.any(np.abs(y[ctl.qp.r_u : ctl.qp.r_soft]) > 1e-3)  # some input bound is active


def test_plan_follows_the_model_it_was_linearized_on(airframe, model):
    # the plan's states obey x_(k+1) = Phi dx_k + GB du_k + d along its own nominal (to OSQP's tolerance)
    ctl = mpc(airframe, model, MPC_EPS=1e-7, MPC_MAX_ITER=10000)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    plan = ctl._plan
    P, q, A, l, u = ctl.qp.data()
    qp = ctl.qp
    rows = slice(qp.r_dyn, qp.r_u)
    residual = (A @ plan.z)[rows] - l[rows]
    assert np.max(np.abs(residual)) < 1e-6
    assert np.allclose(plan.X[0], X0 - ctl.x_e, atol=1e-8)


def test_a_pinned_span_is_held_in_the_whole_plan(airframe, model):
    ctl = mpc(airframe, model)
    trim = ctl.set_target(FlightTarget(40.0, 5000.0, xi=0.5))
    assert trim.xi == 0.5
    cmd = _cmd(ctl, X0)
    assert cmd[2] == 0.5
    assert np.allclose(ctl._plan.U[:, 2] + ctl.u_e[2], 0.5, atol=1e-9)


def test_travel_is_read_from_the_vehicle_parameters_at_every_solve(airframe, model):
    p = ParamStore(None)
    p.set("CTRL_TYPE", CONTROLLERS.index("mpc"))
    ctl = build("mpc", ControllerContext.from_params(p.get, TrimCache(airframe), model))
    ctl.set_target(TARGET)
    assert _cmd(ctl, X0)[1] > 60.0  # it wants much throttle from x_n(0)
    p.set("THR_MAX", 55.0)
    ctl._tick = 0
    assert _cmd(ctl, X0)[1] <= 55.0
    assert np.all(ctl._plan.U[:, 1] + ctl.u_e[1] <= 55.0 + 0.05)  # the plan: to OSQP's tolerance


# --------------------------------------------------------------------------- determinism and budgets


def test_a_lockstep_flight_repeats_exactly():
    from gcs_tools.scenarios import fly, load_scenario

    s = replace(load_scenario("turbulence-moderate"), duration_s=12.0)
    a = fly(s, "mpc", 3, trajectory=True)
    b = fly(s, "mpc", 3, trajectory=True)
    assert a.stats["solves"] == 120 and a.stats["fallbacks"] == 0
    for k, v in a.trajectory.items():
        assert np.array_equal(v, b.trajectory[k], equal_nan=True), k
    assert a.metrics == b.metrics or all(
        a.metrics[k] == b.metrics[k] or (a.metrics[k] != a.metrics[k] and b.metrics[k] != b.metrics[k])
        for k in a.metrics
    )


def test_lockstep_budgets_iterations_only_and_real_time_adds_the_clock(airframe, model):
    ctl = mpc(airframe, model)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    assert ctl.qp._solver.settings.time_limit == NO_TIME_LIMIT
    assert ctl.qp._solver.settings.max_iter == ctl.settings.max_iter
    fast = MpcController(ctl.trims, model, replace(ctl.settings, budget_s=1e-9), ctl.limits)
    fast.set_lockstep(False)
    fast.set_target(TARGET)
    cmd = np.array(_cmd(fast, X0))
    assert fast.qp._solver.settings.time_limit == 1e-9
    assert fast.fallbacks["lqr"] == 1 and sum(fast.failures.values()) == 1
    lo, hi, _ = fast._bounds()
    assert np.allclose(cmd, np.clip(fast.u_e - fast.K_lqr @ (X0 - fast.x_e), lo, hi))
    fast.set_lockstep(True)
    fast._tick = 0
    _cmd(fast, X0)
    assert fast.qp._solver.settings.time_limit == NO_TIME_LIMIT


# --------------------------------------------------------------------------- fallbacks


def test_unsolved_qp_falls_back_to_the_lqr_without_a_plan(airframe, model):
    ctl = mpc(airframe, model, MPC_MAX_ITER=1)
    ctl.set_target(TARGET)
    cmd = np.array(_cmd(ctl, X0))
    lo, hi, _ = ctl._bounds()
    assert np.allclose(cmd, np.clip(ctl.u_e - ctl.K_lqr @ (X0 - ctl.x_e), lo, hi), rtol=0, atol=1e-12)
    s = ctl.stats()
    assert s["fallback_kinds"]["lqr"] == 1 and s["failures"] == {"maximum iterations reached": 1}
    assert ctl.solve_check(X0).startswith("OSQP: maximum iterations reached")


def test_unsolved_qp_flies_the_last_good_plan_then_the_lqr(airframe, model, monkeypatch):
    ctl = mpc(airframe, model)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    good = ctl._plan
    real = ctl.qp.solve

    def unsolved(*a, **kw):
        return replace(real(*a, **{**kw, "max_iter": 1}), status="maximum iterations reached")

    monkeypatch.setattr(ctl.qp, "solve", unsolved)
    n = ctl.settings.substeps
    lo, hi, rate = ctl._bounds()
    u_prev = np.array(ctl._u_prev)
    for k in range(1, ctl.settings.horizon):
        for _ in range(n):
            cmd = np.array(_cmd(ctl, X0))
        want = np.clip(np.clip(good.U[k] + ctl.u_e, u_prev - rate, u_prev + rate), lo, hi)
        assert np.allclose(cmd, want, rtol=0, atol=1e-12), k
        u_prev = cmd
    assert ctl.fallbacks["last_good"] == ctl.settings.horizon - 1 and ctl.fallbacks["lqr"] == 0
    for _ in range(n):
        _cmd(ctl, X0)  # the plan is spent: the LQR
    assert ctl.fallbacks["lqr"] == 1 and ctl._plan is None


def test_a_state_the_model_cannot_use_flies_the_lqr(airframe, model):
    ctl = mpc(airframe, model)
    ctl.set_target(TARGET)
    cmd = _cmd(ctl, [np.nan, 0.1, 0.1, 0.0, 5000.0])
    assert np.all(np.isfinite(cmd))
    assert ctl.fallbacks["lqr"] + ctl.fallbacks["non_finite_command"] >= 1
    ctl._tick = 0
    cmd = _cmd(ctl, [40.0, 0.1, 0.1, 0.0, 1e12])  # the atmosphere fit has no air there
    assert np.all(np.isfinite(cmd))


def test_a_cold_start_relinearizes_along_its_own_plan(airframe, model):
    ctl = mpc(airframe, model)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    assert ctl.cold_starts == 1 and len(ctl._iterations) == COLD_PASSES
    for _ in range(ctl.settings.substeps):
        _cmd(ctl, X0)
    assert ctl.cold_starts == 1 and len(ctl._iterations) == COLD_PASSES + 1  # warm: one pass
    assert ctl.solve_check(X0) == ""
    assert ctl.cold_starts == 2 and ctl._plan is not None  # the flight's plan kept


# --------------------------------------------------------------------------- configuration


def test_parameters_are_appended_with_units_and_the_design_is_checked(airframe, model):
    names = [s.name for s in SPECS]
    mpc_names = [n for n in names if n.startswith("MPC_")]
    assert mpc_names and names[-len(mpc_names) :] == mpc_names  # appended after every older parameter
    assert CONTROLLERS[-1] == "mpc"
    assert all(s.unit for s in SPECS if s.name.startswith("MPC_"))
    assert mpc(airframe, model, MPC_DT=0.026).settings.substeps == 3  # rounded to whole physics steps
    with pytest.raises(ConfigurationError, match="whole number"):
        MpcSettings(q=GAME_Q, r=(1500.0, 0.25), dt_s=0.015)
    with pytest.raises(ConfigurationError, match="rate"):
        MpcSettings(q=GAME_Q, r=(1500.0, 0.25), span_rate_per_s=0.0)
    assert MpcSettings(q=GAME_Q, r=(1500.0, 0.25), dt_s=0.05).substeps == 5


def test_about_the_file_trim_the_models_drift_is_bent_to_hold_it(airframe, model):
    """Where the learned model has no level trim (45 m/s at 8700 m: it needs alpha = 1.02 rad) the plan is about
    the airframe file's trim, and the prediction's residual there is taken out: at the trim the model predicts
    the trim, so a plan from the trim holds it; elsewhere it is the model's residual less that one."""
    ctl = mpc(airframe, model)
    far = FlightTarget(45.0, 8700.0)
    trim = ctl.set_target(far)
    assert ctl.stats()["file_trim_targets"] == 1
    zero_x, zero_u = np.zeros((1, N_X)), np.zeros((1, N_U))
    raw = LearnedDynamics(model, model.control_airframe(airframe)).along(
        ctl.x_e[None], ctl.u_e[None], ctl.x_e, ctl.u_e, ctl.settings.dt_s
    )[2][0]
    assert np.abs(raw).max() > 1e-3  # the model alone would drift away from the file's trim
    assert np.allclose(ctl._model_along(zero_x, zero_u)[2], 0.0, atol=1e-12)
    off = np.array([[1.0, 0.01, 0.0, 0.0, 5.0]])
    bent = ctl._model_along(off, zero_u)[2][0]
    ctl._bend = None
    assert np.allclose(bent, ctl._model_along(off, zero_u)[2][0] - raw, rtol=0, atol=1e-12)
    ctl.set_target(far)
    u = np.array(_cmd(ctl, np.asarray(trim.state)))
    assert np.allclose(u, ctl.u_e, atol=1e-3)  # at the trim, the trim's inputs
    ctl.set_target(TARGET)  # the model's own trim again: nothing bent
    assert ctl._bend is None and ctl.stats()["file_trim_targets"] == 2  # both flights to the far target


def test_a_new_model_retrims_and_the_plan_restarts(airframe, model):
    from autopilot.learning.bundle import unpack_bundle

    meta, arrays, digest = unpack_bundle(default_bundle_path().read_bytes())
    arrays = dict(arrays)
    arrays["a"] = arrays["a"] * (1.0 + 0.01 * np.random.default_rng(7).standard_normal(arrays["a"].shape))
    other = LearnedModel(meta, arrays, digest + "-perturbed")
    ctl = mpc(airframe, model)
    t0 = ctl.set_target(TARGET)
    _cmd(ctl, X0)
    ctl.set_model(other)
    assert ctl.model_swaps == 1 and ctl._plan is None and ctl.trim != t0
    assert np.all(np.isfinite(_cmd(ctl, X0))) and ctl.fallbacks["lqr"] == 0


def test_shapes_of_the_plan(airframe, model):
    ctl = mpc(airframe, model, MPC_HORIZON=7)
    ctl.set_target(TARGET)
    _cmd(ctl, X0)
    p = ctl._plan
    assert p.X.shape == (8, N_X) and p.U.shape == (7, N_U) and p.S.shape == (7, 2)


# --------------------------------------------------------------------------- through MAVLink


@pytest.mark.slow
@pytest.mark.process
def test_through_mavlink_the_mpc_flies_the_J_it_flies_in_process():
    from gcs_tools.scenarios import fly, load_scenario
    from gcs_tools.scenarios.parity import GOAL_PCT

    s = replace(load_scenario("paper"), duration_s=20.0)
    a = fly(s, "mpc", 0)
    b = fly(s, "mpc", 0, through="mavlink")
    print(f"\nmpc paper 20 s: J {a.metrics['J']:.2f} in process, {b.metrics['J']:.2f} through MAVLink")
    assert abs(b.metrics["J"] / a.metrics["J"] - 1.0) * 100.0 < GOAL_PCT
    assert b.stats["controller"] == "mpc" and b.stats["solves"] >= 200 and b.stats["fallbacks"] == 0


def test_preparing_in_refresh_changes_nothing_but_when_the_work_is_done(airframe, model):
    a, b = mpc(airframe, model), mpc(airframe, model)
    for c in (a, b):
        c.set_target(TARGET)
    rng = np.random.default_rng(5)
    for step in range(4 * a.settings.substeps):
        x = X0 + rng.normal(size=5) * [0.1, 0.001, 0.001, 0.001, 0.1]
        assert _cmd(a, x) == _cmd(b, x), step
        a.refresh()  # b prepares at its control instants instead
    assert len(a._prepare_s) == 4 and not b._prepare_s
    assert a.stats()["iterations"] == b.stats()["iterations"]


def test_compiled_preparation_is_the_numpy_one_to_rounding(airframe, model):
    from morph_core import kernels

    lin = learned_linearize(model, airframe, 40.0, 5000.0, 0.2)
    x_e, u_e = np.array(lin.trim.state), np.array([*lin.trim.inputs, 0.2])
    rng = np.random.default_rng(11)
    X = x_e + rng.normal(size=(25, 5)) * [3, 0.04, 0.04, 0.05, 20]
    U = np.column_stack([rng.uniform(-0.7, 0.7, 25), rng.uniform(0, 100, 25), rng.uniform(-0.1, 1.1, 25)])
    with kernels.forced(False):
        numpy_path = LearnedDynamics(model, airframe)
    with kernels.forced(True):
        compiled = LearnedDynamics(model, airframe)
    if not compiled.compiled:
        pytest.skip("numba is not available")
    for dt_s in (0.01, 0.1, 0.5):
        for a, b in zip(numpy_path.along(X, U, x_e, u_e, dt_s), compiled.along(X, U, x_e, u_e, dt_s)):
            assert np.allclose(a, b, rtol=1e-11, atol=1e-12)


def test_bench_mpc_report_is_read_from_its_results():
    from gcs_tools.bench import mpc as bench

    row = {
        "J": 2500.0,
        "failed": False,
        "fallbacks": 0,
        "step_ms": {"median": 0.01, "p99": 1.5},
        "cpu_s": 1.2,
        "flown_s": 60.0,
        "cpu_per_simulated_s": 0.02,
        "iterations": {"median": 20.0, "max": 90},
        "solver": {
            "solve_time_p99_s": 0.001,
            "solve_cpu_p99_s": 0.0009,
            "prepare_time_p99_s": 0.0004,
            "prepare_cpu_p99_s": 0.0003,
        },
        "load_average": [1.0, 1.1],
    }
    ref = {**row, "step_ms": {"median": 0.01, "p99": 0.05}, "solver": None, "iterations": None}
    link = {
        "J": 2500.0,
        "latency_ms": {"median": 0.2, "p99": 2.0},
        "fallbacks": 0,
        "solver": None,
        "iterations": None,
        "load_average": [1.0, 1.0],
    }
    r = {
        "date": "2026-12-20",
        "machine": {"cpus": 2, "platform": "Linux", "python": "3.11"},
        "seconds": 60.0,
        "goal_p99_ms": 5.0,
        "in_process": {"paper": {"mpc": row, "lqr_learned": ref}},
        "mavlink_lockstep": {"mpc": link},
        "real_time": {"mpc": {**link, "latency_ms": {"median": 0.3, "p99": 6.0}}},
    }
    r["campaign_cost"] = bench._campaign_cost(r["in_process"])
    r["goals"] = {"p99_ms": {"real_time": 6.0}, "p99_met": {"real_time": False}}
    text = bench.markdown(r)
    assert "| paper | mpc | 2500 | 0.010 / 1.500 |" in text and "1.00 / 0.90" in text
    assert "real_time 6.00 ms (NOT met)" in text and "In CPU time" not in text
    solver = {"solve_cpu_p99_s": 0.002, "prepare_cpu_p99_s": 0.001}
    r["mavlink_lockstep"]["mpc"]["solver"] = solver
    r["real_time"]["mpc"]["solver"] = {"solve_cpu_p99_s": 0.005, "prepare_cpu_p99_s": 0.001}
    cpu = bench.cpu_goals(r)
    assert cpu["cpu_p99_ms"] == pytest.approx({"in_process_lockstep": 0.9, "mavlink_lockstep": 2.0, "real_time": 5.0})
    assert cpu["cpu_p99_met"] == {
        "in_process_lockstep": True,
        "mavlink_lockstep": True,
        "real_time": False,
    }  # 5.0: not under
    r["goals"].update(cpu)
    assert (
        "In CPU time (the larger of the solve's and the preparation's p99): in_process_lockstep 0.90 ms (met)"
        in bench.markdown(r)
    )
    c = r["campaign_cost"]["per_controller"]["mpc"]
    assert c["cpu_s_per_60_s_flight"] == pytest.approx(1.2)
    assert c["full_suite_cpu_s"] == pytest.approx(0.02 * r["campaign_cost"]["full_suite_simulated_s_per_controller"])


def test_versus_the_mpc_from_a_campaign_table(tmp_path):
    from gcs_tools.bench import mpc as bench

    rows = []
    for seed in range(8):
        for ctl, j in (("mpc", 100.0 + seed), ("better", 90.0 + seed), ("worse", 120.0 + seed)):
            rows.append(
                {
                    "scenario": "s",
                    "class": "k",
                    "seed": seed,
                    "airframe": "nominal",
                    "controller": ctl,
                    "J": j,
                    "failed": ctl == "worse" and seed == 0,
                    "failure_reason": "",
                }
            )
    path = tmp_path / "cells.csv"
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    read = bench.read_cells(path)
    assert read[0]["J"] == 100.0 and read[2]["failed"] is True and read[3]["seed"] == 1
    v = bench.versus(read, n_boot=200)["k"]
    assert v["beat_mpc_clearly"] == ["better"] and v["best_against_mpc"] == "better"
    assert v["rivals"]["better"]["win_rate"]["rate"] == 1.0 and v["rivals"]["worse"]["win_rate"]["rate"] == 0.0
    assert v["rivals"]["worse"]["saving"]["excluded"] == 1 and v["ranking"] == ["better", "mpc", "worse"]
    text = bench.versus_markdown({"k": v})
    assert "Clearly better than the MPC (win-rate CI above 50 %): `better`." in text and "| better | 94 [" in text
    assert "no date" in bench.campaign_header(tmp_path)
    (tmp_path / "summary.json").write_text(
        json.dumps(
            {
                "date": "2026-12-20 21:16:37 UTC",
                "plan": {"suite": "quick"},
                "machine": {"cpus": 2, "platform": "Linux", "python": "3.11"},
            }
        )
    )
    out = tmp_path / "v.md"
    assert bench.main(["versus", str(tmp_path), "--markdown", str(out)]) == 0
    assert out.read_text().startswith("The MPC against the others per class, campaign `quick` of 2026-12-20 21:16:37")


def test_design_variants_fly_their_parameters():
    from gcs_tools.bench import mpc as bench

    r = bench.variants(names=("default", "MPC_DT=0.05"), scenarios=(("paper", (0,)),), duration_s=3.0)
    by = {f["variant"]: f for f in r["flights"]}
    assert set(by) == {"default", "MPC_DT=0.05", "lqr_learned"}
    assert by["default"]["J"] != by["MPC_DT=0.05"]["J"]  # the parameter reached the controller
    assert by["lqr_learned"]["solve_cpu_p99_ms"] is None and by["default"]["solve_cpu_p99_ms"] > 0
    text = bench.variants_markdown(r)
    assert text.count("\n| ") == 5 and "| MPC_DT=0.05 | " in text and "paper J" in text
