"""The controllers behind the one interface (DESIGN section 6; paper Section V).

Built the way the vehicle builds them (``build_controller`` from a ParamStore),
checked against quantities computed here: the trim inputs, scipy's CARE for the
LQR fallback, the coupled Riccati equations of the game in the paper's form, and
closed-loop flights of the truth plant in process.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import Controller, FlightTarget
from autopilot.controllers.csdre import CsdreController
from autopilot.controllers.nash import (
    GameProblem,
    NashSolution,
    coupled_residuals,
    solve_nash,
)
from autopilot.learning.bundle import unpack_bundle
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.params import CONTROLLERS, SPECS, ParamStore
from autopilot.trim_cache import TrimCache
from autopilot.vehicle import build_controller
from morph_core.airframe import load_airframe
from morph_core.longitudinal import control_matrix
from morph_core.simlink import ActuatorCommand
from sitl_plant.plant import Plant
from sitl_plant.settings import load_settings

TARGET = FlightTarget(40.0, 5000.0)
XI_E = 0.2
# The autopilot airframe's trim at 40 m/s, 5000 m, xi = 0.2.
TRIM_ELEVATOR_RAD = -0.289036
TRIM_THROTTLE_PCT = 42.6191
LEARNED_TRIM = (
    "csdre_paper",
    "csdre_manifold",
    "adp",
    "lqr_learned",
    "sdre_coop",
    "mpc",
)  # the learned model's trim by default
X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper's initial state x_n(0)
X_OFF = np.array([38.0, 0.15, 0.14, 0.03, 4995.0])  # another state off trim
X_OFF2 = np.array([41.5, 0.11, 0.135, -0.02, 5006.0])
# Paper Section V: the cost J is weighed with the game's Q_u and R_u.
QU_COST = np.diag([20.0, 2000.0, 700.0, 200.0, 2.0])
RU_COST = np.diag([1500.0, 0.25])
# Controllers built here run as in lockstep: their solves are bounded by iterations alone, so
# these tests check the algorithm, never the speed of the machine. An iteration budget no solve
# here comes near (the default NASH_MAX_ITER is 20).
GENEROUS_ITERATIONS = 200


@pytest.fixture(scope="module")
def design_airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def trims(design_airframe):
    return TrimCache(design_airframe)


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


@pytest.fixture(scope="module")
def other_model():
    """The shipped bundle with every a_k perturbed by ~1 %: a plausible model update."""
    meta, arrays, digest = unpack_bundle(default_bundle_path().read_bytes())
    rng = np.random.default_rng(7)
    arrays2 = dict(arrays)
    arrays2["a"] = arrays["a"] * (1.0 + 0.01 * rng.standard_normal(arrays["a"].shape))
    return LearnedModel(meta, arrays2, digest + "-perturbed")


def params_for(tmp_path, name, **values):
    """The games here are the paper's static-span form (GAME_SPAN_STATE 0) unless a test asks otherwise: the
    span-state form has tests of its own (tests/test_span_designs.py)."""
    p = ParamStore(tmp_path / f"params_{name}.json")
    p.set("CTRL_TYPE", CONTROLLERS.index(name))
    values.setdefault("GAME_SPAN_STATE", 0)
    for k, v in values.items():
        p.set(k, v)
    return p


def build(tmp_path, trims, model, name="csdre_manifold", **values):
    return build_controller(params_for(tmp_path, name, **values), trims, model)


def game_weights(params, mode):
    q = np.diag([params.get(n) for n in ("GAME_Q_V", "GAME_Q_ALPHA", "GAME_Q_THETA", "GAME_Q_Q", "GAME_Q_H")])
    r = np.diag([params.get("GAME_R_ELEV"), params.get("GAME_R_THR")])
    r_a = params.get("GAME_RA_PAPER" if mode == "paper" else "GAME_RA_MANI")
    return q, r, r_a


def reference_lqr_gain(trims, params):
    """K = R^-1 B^T P at the trim, with the game's weights (the CSDRE's last resort)."""
    lin = trims.get(TARGET.airspeed_m_s, TARGET.alt_m, XI_E)
    q, r, _ = game_weights(params, "manifold")
    P = solve_continuous_are(lin.A, lin.B, q, r)
    return np.linalg.solve(r, lin.B.T @ P)


def as_array(cmd: ActuatorCommand) -> np.ndarray:
    return np.array([cmd.elevator_rad, cmd.throttle_pct, cmd.xi])


def saturate(cmd: ActuatorCommand) -> ActuatorCommand:
    return ActuatorCommand(
        min(0.7, max(-0.7, cmd.elevator_rad)),
        min(100.0, max(0.0, cmd.throttle_pct)),
        min(1.0, max(0.0, cmd.xi)),
    )


def step(ctl, x):
    """One control step as the vehicle runs it: the command, then (once it is out) the
    controller's preparation of the next step, which for a pipelined game is the solve at x."""
    cmd = ctl.command(x)
    refresh = getattr(ctl, "refresh", None)
    if refresh is not None:
        refresh()
    return cmd


def fly(ctl, truth_airframe, seconds):
    """Closed loop with the truth plant from its default initial state.

    Returns (J, final plant state, final actuator positions); J = 1/2 int ||x - x_e||^2_Qu
    + ||u - u_e||^2_Ru dt over the plant's actual elevator and throttle positions.
    """
    settings = load_settings()
    plant = Plant(truth_airframe, settings)
    trim = ctl.set_target(TARGET)
    x_e, u_e = np.array(trim.state), np.array(trim.inputs)
    dt = settings.step_s
    J = 0.0
    for _ in range(round(seconds / dt)):
        plant.set_demand(saturate(step(ctl, plant.sample().state)))
        plant.step()
        a = plant.actuators
        dx = np.array(plant.state) - x_e
        du = np.array([a.elevator_rad, a.throttle_pct]) - u_e
        J += 0.5 * (dx @ QU_COST @ dx + du @ RU_COST @ du) * dt
    return J, np.array(plant.state), plant.actuators


# --------------------------------------------------------------------------- every controller


@pytest.mark.parametrize("name", CONTROLLERS)
def test_each_controller_holds_the_trim(tmp_path, trims, model, name):
    # Default parameters: in lockstep the budget is iterations, so no fallback (which holds u_e and
    # xi_e without the game's delta = 0 -> xi_e being exercised) can come from a slow machine.
    ctl = build(tmp_path, trims, model, name)
    assert isinstance(ctl, Controller)
    assert ctl.name == name
    trim = ctl.set_target(TARGET)
    assert trim.xi == pytest.approx(XI_E, abs=1e-12)
    if name in LEARNED_TRIM:
        # the learned model's own equilibrium (TRIM_SRC 1), which on the nominal aircraft the model
        # was trained on lies within its error of the airframe's
        x, u = np.array(trim.state), np.array(trim.inputs)
        g = np.array(control_matrix(trims.airframe, x))
        assert np.max(np.abs(model.drift(x, XI_E) + g @ u)) < 1e-9
        assert trim.inputs[0] == pytest.approx(TRIM_ELEVATOR_RAD, abs=1e-3)
        assert trim.inputs[1] == pytest.approx(TRIM_THROTTLE_PCT, abs=0.05)
        assert (trim.inputs[0], trim.inputs[1]) != pytest.approx((TRIM_ELEVATOR_RAD, TRIM_THROTTLE_PCT), abs=1e-6)
    else:
        assert trim.inputs[0] == pytest.approx(TRIM_ELEVATOR_RAD, abs=1e-6)
        assert trim.inputs[1] == pytest.approx(TRIM_THROTTLE_PCT, abs=1e-4)
    cmd = ctl.command(trim.state)
    assert isinstance(cmd, ActuatorCommand)
    # x = 0: u = u_e and, for the game, delta = 0 maps back to the span xi_e
    assert cmd.elevator_rad == pytest.approx(trim.inputs[0], abs=1e-12)
    assert cmd.throttle_pct == pytest.approx(trim.inputs[1], abs=1e-10)
    assert cmd.xi == pytest.approx(XI_E, abs=1e-9)
    stats = ctl.stats()
    assert stats["controller"] == name and stats["fallbacks"] == 0
    if name.startswith("csdre"):
        assert stats["solver"]["usable"] == 1  # the command came from the Nash pair


# --------------------------------------------------------------------------- CSDRE fallbacks


def raise_linalg(problem, start, **kw):
    raise np.linalg.LinAlgError("injected: Schur decomposition failed")


def return_nan(problem, start, **kw):
    return NashSolution.failed(problem, "injected NaN gains", cold_start=start is None)


def return_not_converged(problem, start, **kw):
    sol = solve_nash(problem, start, **{**kw, "max_iter": 1, "deadline": None})
    assert not sol.converged and sol.finite  # finite gains, but not a Nash pair yet
    return sol


def return_not_stabilizing(problem, start, **kw):
    return dataclasses.replace(solve_nash(problem, start, **kw), max_real_eig=0.5)


FAILURES = {
    "exceptions": raise_linalg,
    "non_finite": return_nan,
    "not_converged": return_not_converged,
    "not_stabilizing": return_not_stabilizing,
}
# NASH_PIPELINE 0: each command solves at its own state; 1: the solve runs after the command,
# for the next one. The fallback gains do not depend on the state, so both give the same commands.
PIPELINE = [0, 1]


@pytest.mark.parametrize("pipeline", PIPELINE)
@pytest.mark.parametrize("kind", FAILURES)
def test_failed_solve_without_good_gains_falls_back_to_lqr(tmp_path, trims, model, kind, pipeline):
    params = params_for(tmp_path, "csdre_manifold", NASH_MAX_ITER=GENEROUS_ITERATIONS, NASH_PIPELINE=pipeline)
    ctl = build_controller(params, trims, model)
    trim = ctl.set_target(TARGET)
    ctl.solver.solver = FAILURES[kind]
    x_e, u_e = np.array(trim.state), np.array(trim.inputs)
    K = reference_lqr_gain(ctl.trims, params)  # the controller's trim source: the learned model's
    for k, x in enumerate((X0, X_OFF, X_OFF2), start=1):
        cmd = step(ctl, x)
        assert np.isfinite(as_array(cmd)).all()
        np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e - K @ (x - x_e), rtol=1e-7, atol=1e-9)
        assert cmd.xi == pytest.approx(XI_E, abs=1e-12)  # span held at xi_e
        assert ctl.fallbacks == {"last_good": 0, "lqr": k, "non_finite_command": 0}
        assert ctl.solver.counters[kind] == k and ctl.solver.counters["usable"] == 0
    assert ctl.stats()["fallbacks"] == 3


@pytest.mark.parametrize("pipeline", PIPELINE)
@pytest.mark.parametrize("kind", ["exceptions", "non_finite", "not_converged"])
def test_failed_solve_after_good_step_uses_last_good_gains(tmp_path, trims, model, kind, pipeline):
    params = params_for(tmp_path, "csdre_manifold", NASH_MAX_ITER=GENEROUS_ITERATIONS, NASH_PIPELINE=pipeline)
    ctl = build_controller(params, trims, model)
    trim = ctl.set_target(TARGET)
    x_e, u_e = np.array(trim.state), np.array(trim.inputs)
    good = []

    def recording(problem, start, **kw):
        good.append(solve_nash(problem, start, **kw))
        return good[-1]

    ctl.solver.solver = recording
    step(ctl, X0)
    assert len(good) == 1 and good[0].usable
    Ku, Ka = good[0].Ku, good[0].Ka

    ctl.solver.solver = FAILURES[kind]
    for k, x in enumerate((X_OFF, X_OFF2), start=1):
        cmd = step(ctl, x)
        assert np.isfinite(as_array(cmd)).all()
        dx = x - x_e
        np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e - Ku @ dx, rtol=1e-12, atol=1e-12)
        assert cmd.xi == pytest.approx(ctl.sdc.span_command(x, -Ka @ dx), abs=1e-12)
        assert cmd.xi != pytest.approx(XI_E, abs=1e-6)  # the morphing player acts
        assert ctl.fallbacks == {"last_good": k, "lqr": 0, "non_finite_command": 0}

    # gains of an earlier trim are no fallback: after a re-target only LQR is left
    ctl.set_target(TARGET)
    cmd = step(ctl, X_OFF)
    np.testing.assert_allclose(
        [cmd.elevator_rad, cmd.throttle_pct],
        u_e - reference_lqr_gain(ctl.trims, params) @ (X_OFF - x_e),
        rtol=1e-7,
        atol=1e-9,
    )
    assert ctl.fallbacks == {"last_good": 2, "lqr": 1, "non_finite_command": 0}

    # the held pair survived the failures: a working solver resumes from it, warm
    ctl.solver.solver = solve_nash
    before = dict(ctl.solver.counters)
    step(ctl, X_OFF)
    assert ctl.solver.counters["usable"] == before["usable"] + 1
    assert ctl.solver.counters["cold_starts"] == before["cold_starts"]
    assert ctl.fallbacks == {"last_good": 2, "lqr": 1, "non_finite_command": 0}


def morphing_weight(ctl, params, mode) -> np.ndarray:
    """R_a as the game uses it: GAME_RA_PAPER per coefficient of a; GAME_RA_MANI per unit of span ratio
    squared, so the manifold coordinate c gets r_a (d xi / d c)^2."""
    _, _, r_a = game_weights(params, mode)
    if mode == "paper":
        return r_a * np.eye(ctl.sdc.m_a)
    return np.diag(r_a * ctl.sdc.manifold.line_coef[:-1] ** 2)


def reference_nash_gains(ctl, params, mode, x_n):
    """(K_u, K_a) of the stabilizing Nash pair at x_n, solved cold and tight, apart from the controller."""
    Q, R, _ = game_weights(params, mode)
    pt = ctl.sdc.at(x_n)
    sol = solve_nash(GameProblem(pt.A, pt.Bu, pt.Ba, Q, Q, R, morphing_weight(ctl, params, mode)), eps=1e-12)
    assert sol.usable
    return sol.Ku, sol.Ka


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("pipeline", PIPELINE)
@pytest.mark.parametrize("mode", ["manifold", "paper"])
def test_non_finite_state_gives_a_finite_command(tmp_path, trims, model, mode, pipeline):
    params = params_for(tmp_path, f"csdre_{mode}", NASH_MAX_ITER=GENEROUS_ITERATIONS, NASH_PIPELINE=pipeline)
    ctl = build_controller(params, trims, model)
    trim = ctl.set_target(TARGET)
    u_e = np.array(trim.inputs)
    bad_states = [
        np.full(5, np.nan),
        np.array([38.0, np.nan, 0.14, 0.03, 4995.0]),
        np.array([38.0, 0.15, 0.14, 0.03, np.inf]),
    ]

    def check_held_trim(x):
        cmd = step(ctl, x)
        assert np.isfinite(as_array(cmd)).all(), cmd
        # nothing is known about the state: the trim inputs and span are held
        np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e, rtol=0, atol=1e-12)
        assert cmd.xi == pytest.approx(XI_E, abs=1e-12)

    # first without any good gains (LQR fallback), then with them (last-good fallback)
    for x in bad_states:
        check_held_trim(x)
    assert ctl.fallbacks == {"last_good": 0, "lqr": 3, "non_finite_command": 3}
    assert np.isfinite(as_array(step(ctl, X_OFF))).all()
    assert ctl.solver.counters["usable"] == 1
    for x in bad_states:
        check_held_trim(x)
    assert ctl.fallbacks == {"last_good": 3, "lqr": 3, "non_finite_command": 6}

    # a bad sample does not poison the next good ones: the Nash gains at X_OFF, no restart
    step(ctl, X_OFF)
    cmd = step(ctl, X_OFF)
    Ku, Ka = reference_nash_gains(ctl, params, mode, X_OFF)
    dx = X_OFF - np.array(trim.state)
    np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e - Ku @ dx, rtol=1e-5)
    assert cmd.xi == pytest.approx(ctl.sdc.span_command(X_OFF, -Ka @ dx), abs=1e-5)
    assert ctl.fallbacks == {"last_good": 3, "lqr": 3, "non_finite_command": 6}
    assert ctl.solver.counters["cold_restarts"] == 0


# --------------------------------------------------------------------------- the Nash pair

# NASH_EPS bounds the relative step of the iterations, not the residual: sweeps converge
# linearly, so the residual may exceed eps by the contraction's 1 / (1 - rho).
DEFAULT_EPS = next(s.default for s in SPECS if s.name == "NASH_EPS")


@pytest.mark.parametrize("eps, bound", [(None, 20 * DEFAULT_EPS), (1e-10, 1e-8)], ids=["default_eps", "tight_eps"])
@pytest.mark.parametrize("mode", ["manifold", "paper"])
def test_gains_solve_the_coupled_riccati_equations(tmp_path, trims, model, mode, eps, bound):
    extra = {} if eps is None else {"NASH_EPS": eps}
    params = params_for(tmp_path, f"csdre_{mode}", NASH_MAX_ITER=GENEROUS_ITERATIONS, **extra)
    ctl = build_controller(params, trims, model)
    ctl.set_target(TARGET)
    Q, R, _ = game_weights(params, mode)
    Ra = morphing_weight(ctl, params, mode)
    for x_n in (X0, X_OFF, X_OFF2):
        Ku, Ka, source = ctl.gains(x_n)
        assert source == "nash"
        sol = ctl.solver.last
        assert np.array_equal(Ku, sol.Ku) and np.array_equal(Ka, sol.Ka)
        Pu, Pa = sol.Pu, sol.Pa
        pt = ctl.sdc.at(x_n)
        problem = GameProblem(pt.A, pt.Bu, pt.Ba, Q, Q, R, Ra)  # checked: Q >= 0, R > 0
        res_u, res_a = coupled_residuals(problem, Pu, Pa)
        assert res_u <= bound and res_a <= bound, (res_u, res_a)

        # the same in the paper's form (A1, A2), with the gains the controller applies
        np.testing.assert_allclose(Ku, np.linalg.solve(R, pt.Bu.T @ Pu), rtol=1e-10, atol=1e-12 * np.abs(Ku).max())
        np.testing.assert_allclose(Ka, np.linalg.solve(Ra, pt.Ba.T @ Pa), rtol=1e-10, atol=1e-12 * np.abs(Ka).max())
        Su, Sa = pt.Bu @ np.linalg.solve(R, pt.Bu.T), pt.Ba @ np.linalg.solve(Ra, pt.Ba.T)
        for P, A_other, S in ((Pu, pt.A - Sa @ Pa, Su), (Pa, pt.A - Su @ Pu, Sa)):
            sym = P @ A_other + (P @ A_other).T
            PSP = P @ S @ P
            res = np.linalg.norm(sym - PSP + Q) / (np.linalg.norm(sym) + np.linalg.norm(PSP) + np.linalg.norm(Q))
            assert res <= bound, res
        Ac = pt.A - pt.Bu @ Ku - pt.Ba @ Ka
        assert np.linalg.eigvals(Ac).real.max() < 0.0
        # x = x_n - x_e: the game is played about the target's trim
        np.testing.assert_allclose(pt.x, x_n - np.array(ctl.trim.state), rtol=0, atol=1e-12)


def test_warm_start_along_a_trajectory(tmp_path, trims, model, airframe):
    # the plant starts where the paper does
    init = load_settings().initial
    assert [init.airspeed_m_s, init.alpha_rad, init.theta_rad, init.q_rad_s, init.alt_m] == X0.tolist()
    ctl = build(tmp_path, trims, model, NASH_MAX_ITER=GENEROUS_ITERATIONS)
    _, x_final, _ = fly(ctl, airframe, 3.0)
    s = ctl.stats()["solver"]
    assert s["solves"] == 300  # one per 10 ms step
    assert s["usable"] == s["solves"], s
    assert s["cold_starts"] == 1 and s["cold_restarts"] == 0, s
    assert s["iterations_median"] <= 6, s
    assert ctl.stats()["fallbacks"] == 0
    assert np.isfinite(x_final).all()


# --------------------------------------------------------------------------- model swap


@pytest.mark.parametrize("pipeline", PIPELINE)
def test_model_swap_retargets(tmp_path, trims, model, other_model, pipeline):
    def controller(name, m):
        (tmp_path / name).mkdir()
        c = build(tmp_path / name, trims, m, NASH_MAX_ITER=GENEROUS_ITERATIONS, NASH_PIPELINE=pipeline)
        c.set_target(TARGET)
        return c

    # what a controller built for either model commands on its first step at X_OFF
    ref_old = as_array(controller("old", model).command(X_OFF))
    new_ctl = controller("new", other_model)
    ref_new = as_array(new_ctl.command(X_OFF))
    assert not np.allclose(ref_new, ref_old, rtol=1e-7, atol=0)  # the models differ visibly

    ctl = controller("swapped", model)
    trim = ctl.trim
    for x in (X0, X_OFF2, X_OFF):
        step(ctl, x)
    old_a_e = ctl.sdc.trim.a_e.copy()
    retrims, cold = ctl.retrims, ctl.solver.counters["cold_starts"]

    ctl.set_model(other_model)
    assert ctl.model_swaps == 1 and ctl.stats()["model_swaps"] == 1
    assert ctl.retrims == retrims + 1
    # the target's trim is the new model's own (TRIM_SRC 1), as a controller built on it has
    assert ctl.trim == new_ctl.trim != trim and ctl.target == TARGET
    trim = ctl.trim
    assert ctl.sdc.model is other_model
    assert not np.allclose(ctl.sdc.trim.a_e, old_a_e)  # re-anchored on the new model
    new_cmd = as_array(step(ctl, X_OFF))
    assert np.isfinite(new_cmd).all()
    # nothing of the old model is used: the new model's gains, from a fresh (not a restarted) solve
    np.testing.assert_allclose(new_cmd, ref_new, rtol=1e-9, atol=1e-12)
    assert ctl.solver.counters["cold_starts"] == cold + 1 and ctl.solver.counters["cold_restarts"] == 0
    assert ctl.fallbacks == {"last_good": 0, "lqr": 0, "non_finite_command": 0}
    ctl.set_target(TARGET)
    assert as_array(step(ctl, trim.state)) == pytest.approx([*trim.inputs, XI_E], abs=1e-12)


def test_model_swap_drops_the_old_models_gains(tmp_path, trims, model, other_model):
    params = params_for(tmp_path, "csdre_manifold", NASH_MAX_ITER=GENEROUS_ITERATIONS)
    ctl = build_controller(params, trims, model)
    trim = ctl.set_target(TARGET)
    ctl.command(X0)
    assert ctl.solver.counters["usable"] == 1
    ctl.set_model(other_model)
    ctl.solver.solver = raise_linalg
    cmd = ctl.command(X_OFF)
    K = reference_lqr_gain(ctl.trims, params)  # the controller's trim source: the learned model's
    trim = ctl.trim  # the new model's own
    np.testing.assert_allclose(
        [cmd.elevator_rad, cmd.throttle_pct],
        np.array(trim.inputs) - K @ (X_OFF - np.array(trim.state)),
        rtol=1e-7,
        atol=1e-9,
    )
    assert ctl.fallbacks == {"last_good": 0, "lqr": 1, "non_finite_command": 0}


# --------------------------------------------------------------------------- closed loop


def test_paper_scenario_csdre_beats_fixed_span_lqr(tmp_path, trims, model, airframe):
    lqr = build(tmp_path, trims, model, "lqr_fixed_span")
    game = build(tmp_path, trims, model, "csdre_manifold", NASH_MAX_ITER=GENEROUS_ITERATIONS)
    assert isinstance(game, CsdreController)
    J_lqr, _, _ = fly(lqr, airframe, 60.0)
    J_game, x_game, act = fly(game, airframe, 60.0)
    print(
        f"\npaper scenario, 60 s: J lqr_fixed_span = {J_lqr:.1f}, J csdre_manifold = {J_game:.1f} "
        f"({100 * (1 - J_game / J_lqr):.1f} % lower)"
    )
    assert abs(x_game[0] - TARGET.airspeed_m_s) < 0.5, x_game
    assert abs(x_game[4] - TARGET.alt_m) < 1.0, x_game
    assert math.isfinite(J_lqr) and math.isfinite(J_game)
    assert J_game <= 0.7 * J_lqr, (J_game, J_lqr)
    assert game.stats()["fallbacks"] == 0
    assert 0.0 <= act.xi <= 1.0


def test_manifold_weight_is_per_unit_of_span(tmp_path, trims, model):
    """GAME_RA_MANI weighs the span ratio, not the manifold coordinate, whose scale each model sets."""
    ctl = build(tmp_path, trims, model, "csdre_manifold", GAME_RA_MANI=125.0)
    slope = ctl.sdc.manifold.line_coef[0]  # d xi / d c of this model
    assert ctl.Ra.shape == (1,) and ctl.Ra[0] == pytest.approx(125.0 * slope**2, rel=1e-12)
    # a span change of d costs the same whatever the coordinate's scale: R_c (d / slope)^2 = 125 d^2
    assert ctl.Ra[0] * (0.1 / slope) ** 2 == pytest.approx(125.0 * 0.1**2, rel=1e-12)
    paper = build(tmp_path, trims, model, "csdre_paper", GAME_RA_PAPER=50.0)
    assert np.array_equal(paper.Ra, np.full(model.n_a, 50.0))
