"""The cooperative SDRE (sdre_coop): its Riccati residual, its reduction to the learned model's span-input
LQR at the trim, warm starts, and the game's fallbacks."""

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.controllers.nash import GameProblem, NashSolveError
from autopilot.controllers.sdre_coop import SdreCoop, joint_residual, solve_joint
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.params import CONTROLLERS, ParamStore
from autopilot.trim_cache import TrimCache
from autopilot.vehicle import build_controller
from morph_core.airframe import load_airframe

TARGET = FlightTarget(40.0, 5000.0)
X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper's x_n(0)
X_OFF = np.array([38.0, 0.15, 0.14, 0.03, 4995.0])


@pytest.fixture(scope="module")
def trims():
    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


def build(trims, model, name="sdre_coop", **values):
    """The static-span form (GAME_SPAN_STATE 0; the span-state form: tests/test_span_designs.py)."""
    p = ParamStore(None)
    p.set("CTRL_TYPE", CONTROLLERS.index(name))
    values.setdefault("GAME_SPAN_STATE", 0)
    for k, v in values.items():
        p.set(k, v)
    return build_controller(p, trims, model)


def problem_at(ctl, x):
    pt = ctl.sdc.at(x)
    return GameProblem(pt.A, pt.Bu, pt.Ba, ctl.Q, ctl.Q, ctl.R, ctl.Ra)


def test_it_is_a_registered_controller_flown_by_the_vehicle(trims, model):
    ctl = build(trims, model)
    assert isinstance(ctl, SdreCoop) and ctl.name == "sdre_coop"
    trim = ctl.set_target(TARGET)
    cmd = ctl.command(trim.state)
    assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == pytest.approx((*trim.inputs, 0.2), abs=1e-9)


def test_the_solution_solves_the_joint_riccati_equation_and_is_the_care(trims, model):
    ctl = build(trims, model)
    ctl.set_target(TARGET)
    prob = problem_at(ctl, X0)
    sol = solve_joint(prob, None, eps=1e-13, max_iter=50)
    assert sol.converged and sol.usable and sol.cold_start
    S = prob.S[0] + prob.S[1]
    F = prob.A.T @ sol.Pu + sol.Pu @ prob.A - sol.Pu @ S @ sol.Pu + prob.Qu
    assert np.linalg.norm(F) / np.linalg.norm(prob.Qu) < 1e-9 and joint_residual(prob, sol.Pu) < 1e-11
    assert np.linalg.eigvals(prob.A - S @ sol.Pu).real.max() < 0
    B = np.hstack([prob.Bu, prob.Ba])
    R = np.diag([*np.diag(prob.Ru), *np.atleast_1d(prob.Ra.diagonal())])
    np.testing.assert_allclose(sol.Pu, solve_continuous_are(prob.A, B, prob.Qu, R), rtol=1e-8)
    np.testing.assert_allclose(sol.Ku, np.linalg.solve(prob.Ru, prob.Bu.T @ sol.Pu), rtol=1e-12)


def test_warm_starts_converge_in_a_few_newton_steps(trims, model):
    ctl = build(trims, model)
    ctl.set_target(TARGET)
    prob0 = problem_at(ctl, X0)
    sol = solve_joint(prob0, None, eps=1e-9)
    warm = solve_joint(problem_at(ctl, X0 + np.array([0.05, 0.001, 0.001, 0.001, 0.05])), (sol.Pu, sol.Pa), eps=1e-9)
    assert not warm.cold_start and warm.converged and warm.iterations <= 3
    unstable = solve_joint(prob0, (-100.0 * np.eye(5), None), eps=1e-9)  # a start that does not stabilize
    assert unstable.cold_start and unstable.converged


def raise_solve(problem, start, **kw):
    raise NashSolveError("injected: no stabilizing solution")


@pytest.mark.parametrize("pipeline", [0, 1])
def test_fallbacks_as_the_games(trims, model, pipeline):
    ctl = build(trims, model, NASH_PIPELINE=pipeline)
    trim = ctl.set_target(TARGET)
    x_e, u_e = np.array(trim.state), np.array(trim.inputs)

    def step(x):
        cmd = ctl.command(x)
        ctl.refresh()
        return cmd

    ctl.solver.solver = raise_solve  # no good gains yet: LQR at the trim, span held
    cmd = step(X0)
    np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e - ctl.K_lqr @ (X0 - x_e), rtol=1e-9)
    assert cmd.xi == pytest.approx(0.2) and ctl.fallbacks["lqr"] >= 1
    ctl.set_target(TARGET)
    ctl.solver.solver = solve_joint
    step(X0)
    step(X0)
    good = ctl._last_good
    assert good is not None
    ctl.solver.solver = raise_solve  # then the last good gains fly
    before = ctl.fallbacks["last_good"]
    cmd = step(X_OFF)
    cmd = step(X_OFF)
    dx = X_OFF - x_e
    np.testing.assert_allclose([cmd.elevator_rad, cmd.throttle_pct], u_e - good[0] @ dx, rtol=1e-12)
    assert ctl.fallbacks["last_good"] > before and ctl.solver.counters["exceptions"] >= 1
