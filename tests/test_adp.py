"""The ADP baseline (model-based actor-critic with Bellman-error extrapolation, span as a third input).

Checked against quantities computed here: finite differences of the basis, the airframe's own
trim Jacobians, scipy's CARE on a linear system, Bellman errors on a fixed set of errors, and
closed-loop flights of the truth plant in process.
"""

import math

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import Controller, FlightTarget
from autopilot.controllers.adp import AdpController, AdpSettings
from autopilot.controllers.adp_basis import BasisError, PolynomialBasis
from autopilot.controllers.adp_experience import Experience
from autopilot.controllers.adp_learning import ActorCritic, AdpGains, AdpLearningError
from autopilot.controllers.adp_model import (
    AdpModel,
    AdpModelError,
    AirframeAdpModel,
    ErrorDynamics,
    LearnedAdpModel,
)
from autopilot.controllers.base import ActuatorLimits
from autopilot.learning.bundle import unpack_bundle
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.params import CONTROLLERS, ParamError, ParamStore
from autopilot.trim_cache import TrimCache
from autopilot.vehicle import build_controller
from morph_core.airframe import load_airframe
from morph_core.errors import ConfigurationError, ModelUnusableError, MorphError, TrimError
from morph_core.longitudinal import derivatives
from sitl_plant import DEFAULT_AIRFRAME as PLANT_AIRFRAME
from sitl_plant import data_path as plant_data
from sitl_plant.plant import Plant
from sitl_plant.settings import load_settings

TARGET = FlightTarget(40.0, 5000.0)
SCALE = np.array([5.0, 0.1, 0.1, 0.1, 10.0])
Q = np.diag([20.0, 2000.0, 700.0, 200.0, 2.0])  # the game's weights (paper Section V)
R = np.diag([1500.0, 0.25, 250.0])  # R_u and the span weight


@pytest.fixture(scope="module")
def airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def trims(airframe):
    return TrimCache(airframe)


@pytest.fixture(scope="module")
def learned():
    return LearnedModel.from_file(default_bundle_path())


@pytest.fixture(scope="module")
def lin(trims):
    return trims.get(TARGET.airspeed_m_s, TARGET.alt_m, 0.2)


# the method's own tests: a span that moves at once, so its command is the actor's (the rate-limited span
# command is tested in tests/test_span_designs.py)
INSTANT_SPAN = ActuatorLimits(span_rate_per_s=1e6)


def controller(trims, learned=None, **kw):
    return AdpController(trims, learned, AdpSettings(**{"model": "airframe", **kw}), INSTANT_SPAN)


def cycle(ctl, x):
    """One control step as the vehicle runs it: the command, then the learning after it."""
    cmd = ctl.command(x)
    ctl.refresh()
    return cmd


# --------------------------------------------------------------------------- the basis


@pytest.mark.parametrize("degree, p", [(2, 15), (3, 50), (4, 120)])
def test_basis_gradients_match_central_differences(degree, p):
    b = PolynomialBasis(SCALE, degree)
    assert b.p == p and b.n_quadratic == 15
    E = np.random.default_rng(3).standard_normal((7, 5)) * SCALE
    G = b.gradients(E)
    h = 1e-6 * SCALE
    numeric = np.stack(
        [(b.values(E + h[i] * np.eye(5)[i]) - b.values(E - h[i] * np.eye(5)[i])) / (2 * h[i]) for i in range(5)],
        axis=-1,
    )
    assert np.abs(G - numeric).max() <= 1e-7 * np.abs(G).max()
    Z = E / SCALE
    assert b.values(E) == pytest.approx(np.prod(Z[:, None, :] ** b.E[None], axis=2), rel=1e-12)
    w = np.random.default_rng(4).standard_normal(p)
    assert b.gradient_dot(E[0], w) == pytest.approx(G[0].T @ w, rel=1e-12)


def test_quadratic_weights_are_the_matrix_they_come_from():
    b = PolynomialBasis(SCALE, 3)
    M = np.random.default_rng(5).standard_normal((5, 5))
    P = M @ M.T
    w = b.weights_from_matrix(P)
    e = np.random.default_rng(6).standard_normal(5) * SCALE
    assert w @ b.values(e) == pytest.approx(e @ P @ e, rel=1e-12)
    assert np.all(w[b.n_quadratic :] == 0)
    assert b.matrix_from_weights(w) == pytest.approx(P, rel=1e-12)


@pytest.mark.parametrize(
    "scale, degree",
    [
        ([5, 0.1, 0.1, 0.1, 0], 2),
        ([5, 0.1, 0.1, 0.1, math.nan], 2),
        ([5, 0.1, 0.1, 0.1, 10], 5),
        ([5, 0.1, 0.1, 0.1, 10], 1),
    ],
)
def test_basis_refuses_what_it_cannot_scale(scale, degree):
    with pytest.raises(BasisError):
        PolynomialBasis(scale, degree)


def test_basis_refuses_errors_of_the_wrong_shape():
    b = PolynomialBasis(SCALE, 2)
    for bad in (np.zeros(4), np.zeros((3, 6)), np.zeros((2, 2, 5))):
        with pytest.raises(BasisError):
            b.gradients(bad)
    with pytest.raises(BasisError):
        b.matrix_from_weights(np.zeros(14))


# --------------------------------------------------------------------------- the models


def test_airframe_error_dynamics_are_the_trim_jacobians(airframe, lin):
    model = AirframeAdpModel(airframe)
    assert isinstance(model, AdpModel)
    dyn = ErrorDynamics.at_trim(model, lin.trim)
    assert np.abs(dyn.F0).max() < 1e-12  # its own trim is an equilibrium
    assert np.abs(dyn.A - lin.A).max() < 1e-12
    assert np.abs(dyn.G0 - np.hstack([lin.B, lin.B_xi])).max() < 1e-12
    F, G = dyn.evaluate(np.zeros((1, 5)))
    assert np.abs(F).max() < 1e-12 and G[0] == pytest.approx(dyn.G0)


def test_the_span_column_is_exact_because_the_fits_are_affine_in_xi(airframe, lin):
    x = np.array(lin.trim.state) + [2.0, 0.03, -0.02, 0.05, 7.0]
    col = AirframeAdpModel(airframe).span_column(x[None, :], 0.2)[0]
    h = 1e-30  # complex step in xi
    ref = [
        v.imag / h
        for v in derivatives(airframe, [complex(v) for v in x], 0.0, 0.0, 0.2 + 1j * h, lib=__import__("cmath"))
    ]
    assert col == pytest.approx(ref, rel=1e-10, abs=1e-12)


def test_learned_model_jacobian_matches_central_differences(airframe, learned, lin):
    model = LearnedAdpModel(learned, airframe)
    assert isinstance(model, AdpModel)
    x = np.array(lin.trim.state) + [1.0, 0.01, 0.02, 0.01, 3.0]
    u = np.array(lin.trim.inputs)
    J = model.jacobian(x, 0.2, u)
    h = 1e-6 * np.maximum(1.0, np.abs(x))

    def f(X):
        return model.drift(X, 0.2) + model.control_matrix(X) @ u

    numeric = ((f(x + np.diag(h)) - f(x - np.diag(h))) / (2 * h[:, None])).T
    assert np.abs(J - numeric).max() < 1e-6 * np.abs(J).max()
    # the kinematic rows come from geometry: theta' = q, h' = V sin(theta - alpha)
    d = model.drift(x[None, :], 0.2)[0]
    assert d[2] == x[3] and d[4] == pytest.approx(x[0] * math.sin(x[2] - x[1]), rel=1e-14)
    assert np.all(model.span_column(x[None, :], 0.2)[0, [2, 4]] == 0)


class NativeDrift:
    """A model offering drift() and drift_span_derivative() (the learned model's newer interface)."""

    def __init__(self, airframe):
        self.inner = AirframeAdpModel(airframe)
        self.calls = 0

    def drift(self, x, xi):
        self.calls += 1
        return self.inner.drift(np.atleast_2d(x), xi)

    def drift_span_derivative(self, x, xi):
        return self.inner.span_column(np.atleast_2d(x), xi)


def test_a_model_with_drift_and_its_span_derivative_is_used_directly(airframe, lin):
    native = NativeDrift(airframe)
    dyn = ErrorDynamics.at_trim(LearnedAdpModel(native, airframe), lin.trim)
    ref = ErrorDynamics.at_trim(AirframeAdpModel(airframe), lin.trim)
    assert native.calls > 0
    E = np.random.default_rng(8).standard_normal((4, 5)) * SCALE * 0.3
    for a, b in zip(dyn.evaluate(E), ref.evaluate(E)):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12)
    assert np.abs(dyn.A - ref.A).max() < 1e-6 * np.abs(ref.A).max()  # central differences there


class BrokenModel:
    """Runs, but gives NaN everywhere."""

    def features(self, x):
        return np.full((len(np.atleast_2d(x)), 5), np.nan)

    def a_at(self, xi):
        return np.ones(25)

    y_scale = np.ones(5)


def test_a_model_that_is_not_finite_at_the_trim_is_refused(trims):
    with pytest.raises(AdpModelError):
        LearnedAdpModel(object(), trims.airframe)
    with pytest.raises(AdpModelError):
        LearnedAdpModel(None, trims.airframe)
    ctl = AdpController(trims, BrokenModel(), AdpSettings(model="learned"), INSTANT_SPAN)
    with pytest.raises(TrimError):  # the vehicle answers a target it cannot trim
        ctl.set_target(TARGET)


# --------------------------------------------------------------------------- the update laws


class LinearModel:
    """x' = A x + B_m [u; xi] about x = 0: the aircraft's linearization as a model."""

    name = "linear"

    def __init__(self, A, Bm):
        self.A, self.Bm = A, Bm

    def drift(self, X, xi):
        return X @ self.A.T + xi * self.Bm[:, 2]

    def span_column(self, X, xi):
        return np.tile(self.Bm[:, 2], (len(X), 1))

    def drift_and_span_column(self, X, xi):
        return self.drift(X, xi), self.span_column(X, xi)

    def control_matrix(self, X):
        return np.broadcast_to(self.Bm[:, :2], (len(X), 5, 2)).copy()

    def jacobian(self, x, xi, u):
        return self.A.copy()


def learn_linear(lin, w0, iterations, discount_until=0):
    """The update laws on the linearized aircraft, quadratic basis, errors drawn in a ball."""
    Bm = np.hstack([lin.B, lin.B_xi])
    model = LinearModel(lin.A, Bm)
    assert isinstance(model, AdpModel)
    dyn = ErrorDynamics(model, np.zeros(5), np.zeros(2), 0.0)
    basis = PolynomialBasis(SCALE, 2)
    ac = ActorCritic(basis, Q, R, AdpGains(kc=1e-6, ka1=0.02, beta=0.3), w0, w0)
    rng = np.random.default_rng(0)
    for k in range(iterations):
        E = rng.standard_normal((25, 5)) * SCALE
        F, G = dyn.evaluate(E)
        lam = max(0.0, 1.0 - k / discount_until) if discount_until else 0.0
        ac.update(ac.bellman(E, F, G, lam), current=True)
    P = solve_continuous_are(lin.A, Bm, Q, R)
    Pc = basis.matrix_from_weights(ac.Wc)
    closed = lin.A - Bm @ np.linalg.solve(R, Bm.T @ basis.matrix_from_weights(ac.Wa))
    return np.linalg.norm(Pc - P) / np.linalg.norm(P), np.linalg.eigvals(closed).real.max(), basis, P


def test_critic_converges_to_the_care_solution_from_a_perturbed_start(lin):
    basis = PolynomialBasis(SCALE, 2)
    P = solve_continuous_are(lin.A, np.hstack([lin.B, lin.B_xi]), Q, R)
    rel, pole, _, _ = learn_linear(lin, 1.3 * basis.weights_from_matrix(P), 1500)
    assert rel < 0.01 and pole < 0


def test_critic_converges_to_the_care_solution_from_zero_with_the_annealed_discount(lin):
    rel, pole, _, _ = learn_linear(lin, np.zeros(15), 3000, discount_until=1800)
    assert rel < 0.01 and pole < 0


def test_from_zero_without_the_discount_the_laws_find_a_non_stabilizing_solution(lin):
    # Why a zero start anneals a discount: every Riccati solution zeroes the Bellman error.
    rel, pole, _, _ = learn_linear(lin, np.zeros(15), 3000)
    assert rel > 0.1 and pole > 0.1  # the LQR pole -0.196 1/s mirrored to +0.196


def test_gains_are_checked():
    for bad in ({"beta": 1.0}, {"ka1": 1.5}, {"kc": -1.0}, {"nu": math.nan}, {"gamma_max": 0.0}):
        with pytest.raises(AdpLearningError):
            AdpGains(**bad)
    with pytest.raises(AdpLearningError):
        ActorCritic(PolynomialBasis(SCALE, 2), Q[:4, :4], R, AdpGains())
    with pytest.raises(AdpLearningError):
        ActorCritic(PolynomialBasis(SCALE, 2), Q, -R, AdpGains())


# --------------------------------------------------------------------------- the controller


def flown_errors(ctl, iterations=200, every=10):
    """Errors like the extrapolation points at the full radius: virtual aircraft flown through the
    model by the controller's initial actor (a fixed set, drawn with its own seed)."""
    exp = Experience(ctl.settings.points, SCALE, ctl.settings.radius_pre, ctl.settings.radius, seed=99)
    out = []
    for k in range(iterations):
        E = exp.batch(np.zeros(5), 0.9)
        F, G = ctl.dyn.evaluate(E)
        exp.advance(ctl.learner.bellman(E, F, G).edot[1:], np.zeros(5), 0.9)
        if k % every == 0:
            out.append(E[1:])
    return np.vstack(out)


def _lqr_started(trims):
    ctl = controller(trims, init="lqr", pre_iterations=0)
    ctl.set_target(TARGET)
    return ctl


def mean_bellman_error(ctl, E):
    F, G = ctl.dyn.evaluate(E)
    return float(np.abs(ctl.learner.bellman(E, F, G).delta).mean())


@pytest.mark.parametrize("init", ["lqr", "zero"])
def test_bellman_error_at_the_extrapolation_points_falls_during_learning(trims, init):
    """Mean |delta| on a fixed set of errors like the extrapolation points (virtual flights from the
    full pre-convergence radius), with the airframe model and the cubic basis, every 40 iterations
    of pre-convergence (spread over commands here, so it can be watched)."""
    ctl = controller(trims, init=init, pre_per_step=20)
    trim = ctl.set_target(TARGET)
    E = flown_errors(_lqr_started(trims))
    curve = [mean_bellman_error(ctl, E)]
    while ctl.pre_done < ctl.settings.pre_iterations:
        cycle(ctl, trim.state)
        if ctl.pre_done % 40 == 0:
            curve.append(mean_bellman_error(ctl, E))
    tail = float(np.mean(curve[-3:]))  # the last 120 iterations
    print(
        f"\n{init}: mean |delta| on {len(E)} fixed errors: {curve[0]:.0f} at the start, "
        f"{tail:.0f} over the last 120 of {ctl.settings.pre_iterations} iterations"
    )
    assert tail < 0.7 * curve[0]
    assert ctl.policy_ok


def test_the_controller_holds_the_trim_and_counts_nothing(trims):
    ctl = controller(trims)
    assert isinstance(ctl, Controller) and ctl.name == "adp"
    trim = ctl.set_target(TARGET)
    cmd = ctl.command(trim.state)
    assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == pytest.approx((*trim.inputs, 0.2), abs=1e-12)
    ctl.refresh()
    assert ctl.stats()["fallbacks"] == 0


def lqr_command(ctl, x):
    u = ctl.u_e - ctl.K_lqr @ (np.asarray(x) - ctl.x_e)
    return (u[0], u[1], u[2])


def test_fallback_engages_on_injected_non_finite_weights(trims):
    ctl = controller(trims, every=1)
    trim = ctl.set_target(TARGET)
    x = np.array(trim.state) + [-2.0, 0.02, 0.01, 0.0, -4.0]
    for _ in range(3):
        cycle(ctl, x)
    good = ctl.learner.Wa.copy()
    ctl.learner.Wa[7] = math.nan
    ctl.command(x)
    ctl.refresh()  # the update sees NaN weights: back to the last good
    assert ctl.fallbacks["non_finite_weights"] == 1
    assert np.array_equal(ctl.learner.Wa, good) and np.all(np.isfinite(ctl.learner.Wc))
    cmd = ctl.command(x)  # and the next command is LQR's
    assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == pytest.approx(lqr_command(ctl, x), rel=1e-12)
    ctl.refresh()
    assert ctl.policy_ok  # a clean update: the actor flies again
    ctl.learner.Wc[:] = math.inf  # the critic too
    cycle(ctl, x)
    assert ctl.fallbacks["non_finite_weights"] == 2 and np.all(np.isfinite(ctl.learner.Wc))
    assert not ctl.policy_ok
    cmd = cycle(ctl, x)
    assert all(math.isfinite(v) for v in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi))
    assert ctl.policy_ok


def test_a_command_that_overflows_is_replaced(trims):
    ctl = controller(trims, every=1)
    trim = ctl.set_target(TARGET)
    x = np.array(trim.state) + [1e300, 0.0, 0.0, 0.0, 0.0]
    cmd = ctl.command(x)  # the actor's cubic terms overflow; LQR's product does not
    assert ctl.fallbacks["non_finite_command"] == 1
    assert (cmd.elevator_rad, cmd.throttle_pct) == pytest.approx(lqr_command(ctl, x)[:2], rel=1e-12)
    assert 0.0 <= cmd.xi <= 1.0  # the span command stays within the travel
    assert all(math.isfinite(v) for v in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi))


def test_fallback_engages_on_diverging_weights(trims):
    ctl = controller(trims, w_max=1e5, every=1)
    trim = ctl.set_target(TARGET)
    cycle(ctl, trim.state)
    ctl.learner.Wa *= 1e3
    cycle(ctl, trim.state)
    assert ctl.fallbacks["weight_norm"] == 1 and np.linalg.norm(ctl.learner.Wa) <= 1e5


def test_an_actor_that_does_not_stabilize_the_trim_is_not_flown(trims):
    x_off = [-2.0, 0.02, 0.01, 0.0, -4.0]
    ctl = controller(trims, init="zero", pre_iterations=0, iterations=0, every=1)
    trim = ctl.set_target(TARGET)  # mu = 0: the open loop, whose altitude pole is -3.5e-6 1/s
    x = np.array(trim.state) + x_off
    assert not ctl.policy_ok
    cmd = cycle(ctl, x)
    assert ctl.fallbacks["unstable_linearization"] == 1
    assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == pytest.approx(lqr_command(ctl, x), rel=1e-12)


def test_an_update_that_breaks_a_stable_actor_is_undone(trims):
    ctl = controller(trims, pre_iterations=0, iterations=0, every=1)
    trim = ctl.set_target(TARGET)
    x = np.array(trim.state) + [-2.0, 0.02, 0.01, 0.0, -4.0]
    good = ctl.learner.Wa.copy()
    ctl.learner.Wa[:] = 0.0
    cycle(ctl, x)
    assert ctl.rejected_updates == 1 and np.array_equal(ctl.learner.Wa, good) and ctl.policy_ok


def test_a_critic_that_does_not_decrease_at_the_state_is_not_flown(trims):
    ctl = controller(trims, pre_iterations=0, iterations=0, every=1)
    trim = ctl.set_target(TARGET)
    x = np.array(trim.state) + [-2.0, 0.02, 0.01, 0.0, -4.0]
    ctl.learner.Wc = -ctl.learner.Wc  # V < 0 everywhere; the actor keeps its weights
    cycle(ctl, x)
    assert not ctl.policy_ok and ctl.fallbacks["value_not_decreasing"] == 1


def test_non_finite_states_give_finite_commands_and_no_learning(trims):
    ctl = controller(trims, every=1)
    ctl.set_target(TARGET)
    for bad in ([math.nan, 0.1, 0.1, 0.0, 5000.0], [40.0, math.inf, 0.1, 0.0, 5000.0]):
        cmd = cycle(ctl, bad)
        assert all(math.isfinite(v) for v in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi))
    assert ctl.skipped_updates == 2 and ctl.learner.iterations == ctl.settings.pre_iterations


def test_same_states_give_bit_identical_commands_and_weights(trims):
    """Lockstep: nothing depends on the clock or on global random state."""
    runs = []
    for _ in range(2):
        np.random.seed(None)
        ctl = controller(trims, init="zero", pre_iterations=200, pre_per_step=7)
        trim = ctl.set_target(TARGET)
        x = np.array(trim.state)
        cmds = []
        for k in range(40):
            c = cycle(ctl, x + [-3.0 + 0.05 * k, 0.01, 0.0, 0.001 * k, -6.0])
            cmds.append((c.elevator_rad, c.throttle_pct, c.xi))
        runs.append((cmds, ctl.learner.Wc.copy(), ctl.learner.Wa.copy()))
    assert runs[0][0] == runs[1][0]
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][2], runs[1][2])


def test_pre_convergence_is_spread_over_steps_and_cached_per_target(trims):
    ctl = controller(trims, pre_iterations=60, pre_per_step=20, every=1)
    trim = ctl.set_target(TARGET)
    for k in range(3):
        cycle(ctl, trim.state)
        assert ctl.pre_done == 20 * (k + 1)
    cycle(ctl, trim.state)  # online now: one iteration per step
    assert ctl.learner.iterations == 61
    assert ctl.pre_seconds is None  # spread: no offline pre-convergence
    w = ctl._cache[ctl.key][1].copy()
    ctl.set_target(FlightTarget(45.0, 5050.0))
    assert ctl.pre_done == 0
    ctl.set_target(TARGET)  # back: the pre-converged weights return
    assert ctl.pre_done == 60 and np.array_equal(ctl.learner.Wa, w)


def test_by_default_pre_convergence_is_done_when_the_target_is_set(trims):
    ctl = controller(trims, every=3)
    trim = ctl.set_target(TARGET)
    assert ctl.pre_done == ctl.learner.iterations == ctl.settings.pre_iterations
    assert ctl.pre_seconds > 0 and ctl.key in ctl._cache and ctl.policy_ok
    for _k in range(6):  # online: one iteration every third command
        cycle(ctl, trim.state)
    assert ctl.learner.iterations == ctl.settings.pre_iterations + 2
    assert len(ctl._update_s) == 2  # only learning steps are timed


def test_experience_restarts_virtual_aircraft_that_leave(trims):
    exp = Experience(6, SCALE, 1.0, 0.3, seed=2)
    e = np.zeros(5)
    exp.batch(e, 0.9)
    exp.advance(np.full((6, 5), np.nan), e, 0.9)  # non-finite: all start again
    assert np.all(np.isfinite(exp.errors)) and np.all(exp.age == 0)
    exp.advance(np.tile(1000 * SCALE, (6, 1)), e, 0.9)  # far beyond the bound
    assert np.all(exp.age == 0)
    assert Experience.radius_factor(0.1) == pytest.approx(0.05) and Experience.radius_factor(0.9) == 1.0


# --------------------------------------------------------------------------- parameters


def test_build_controller_takes_the_adp_parameters(tmp_path, trims, learned):
    p = ParamStore(tmp_path / "p.json")
    p.set("CTRL_TYPE", CONTROLLERS.index("adp"))
    p.set("ADP_INIT", 0)
    p.set("ADP_MODEL", 0)
    p.set("ADP_DEGREE", 4)
    ctl = build_controller(p, trims, learned)
    assert isinstance(ctl, AdpController)
    assert (ctl.settings.init, ctl.settings.model, ctl.basis.p) == ("zero", "airframe", 120)
    assert ctl.settings.r_span == p.get("ADP_R_SPAN") and ctl.settings.q[0] == p.get("GAME_Q_V")
    for name, bad in (("ADP_DEGREE", 5), ("ADP_INIT", 2), ("ADP_KA1", math.nan), ("ADP_POINTS", 1)):
        with pytest.raises(ParamError):
            p.set(name, bad)
    p.set("ADP_MODEL", 1)
    with pytest.raises(ModelUnusableError):  # the learned model, but none loaded
        build_controller(p, trims, None)


def test_settings_are_checked():
    for bad in ({"init": "random"}, {"model": "truth"}, {"points": 1}, {"r_span": 0.0}, {"radius": -1.0}):
        with pytest.raises(ConfigurationError):
            AdpSettings(**bad)


# --------------------------------------------------------------------------- closed loop


def fly(ctl, seconds=60.0):
    plant = Plant(load_airframe(plant_data(PLANT_AIRFRAME)), load_settings())
    trim = ctl.set_target(TARGET)
    x_e = np.array(trim.state)
    worst = 0.0
    last_out = 0.0
    for k in range(round(seconds / 0.01)):
        cmd = cycle(ctl, plant.sample().state)
        assert all(math.isfinite(v) for v in (cmd.elevator_rad, cmd.throttle_pct, cmd.xi))
        plant.set_demand(
            type(cmd)(
                min(0.7, max(-0.7, cmd.elevator_rad)),
                min(100.0, max(0.0, cmd.throttle_pct)),
                min(1.0, max(0.0, cmd.xi)),
            )
        )
        plant.step()
        dx = np.array(plant.state) - x_e
        worst = max(worst, abs(dx[1]))
        if abs(dx[0]) > 0.5 or abs(dx[4]) > 1.0:
            last_out = (k + 1) * 0.01
    return last_out, np.array(plant.state) - x_e, worst


@pytest.mark.slow
@pytest.mark.parametrize("model, init", [("learned", "lqr"), ("learned", "zero"), ("airframe", "zero")])
def test_adp_settles_in_the_paper_scenario(trims, learned, model, init):
    ctl = AdpController(trims, learned, AdpSettings(model=model, init=init), INSTANT_SPAN)
    settle, final, worst_alpha = fly(ctl)
    print(f"\n{model}/{init}: settled (0.5 m/s, 1 m) at {settle:.1f} s, fallbacks {ctl.fallbacks}")
    assert settle < 40.0 and abs(final[0]) < 0.05 and abs(final[4]) < 0.1
    assert worst_alpha < 0.15


def test_learned_drift_is_the_model_as_flown_with_the_geometry_rows(airframe, learned, lin):
    model = LearnedAdpModel(learned, airframe)
    X = np.array(lin.trim.state) + np.random.default_rng(12).standard_normal((6, 5)) * SCALE * 0.5
    for xi in (0.2, 0.3):
        f = model.drift(X, xi)
        ref = learned.f_as_flown(X, np.full(len(X), xi))
        assert f[:, [0, 1, 3]] == pytest.approx(ref[:, [0, 1, 3]], rel=1e-12, abs=1e-12)
        h = 1e-4
        slope = (learned.f_as_flown(X, np.full(6, xi + h)) - learned.f_as_flown(X, np.full(6, xi - h))) / (2 * h)
        assert model.span_column(X, xi)[:, [0, 1, 3]] == pytest.approx(slope[:, [0, 1, 3]], rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("degree", [2, 3, 4])
def test_the_tensor_form_has_the_basis_gradient(degree):
    b = PolynomialBasis(SCALE, degree)
    rng = np.random.default_rng(degree)
    w = rng.standard_normal(b.p)
    form = b.form(w)
    M = rng.standard_normal((3, 5))
    actor = form.times_gradient(M)
    for e in rng.standard_normal((5, 5)) * SCALE:
        assert form.gradient(e) == pytest.approx(b.gradient_dot(e, w), rel=1e-12, abs=1e-12)
        assert actor(e) == pytest.approx(M @ b.gradient_dot(e, w), rel=1e-10, abs=1e-10)


def test_the_command_is_the_actor_of_the_method(trims):
    ctl = controller(trims, every=1)
    trim = ctl.set_target(TARGET)
    x = np.array(trim.state) + [-2.0, 0.02, 0.01, 0.0, -4.0]
    cycle(ctl, x)
    cmd = ctl.command(x)  # mu = -1/2 R^-1 G^T grad(sigma)^T W_a
    mu = ctl.learner.actor(ctl.basis.gradient_dot(x - ctl.x_e, ctl.learner.Wa), ctl._G_held)
    assert (cmd.elevator_rad, cmd.throttle_pct, cmd.xi) == pytest.approx(ctl.u_e + mu, rel=1e-12)


def test_a_model_update_keeps_the_weights_and_learns_on(trims, learned):
    ctl = AdpController(trims, learned, AdpSettings(every=1), INSTANT_SPAN)
    trim = ctl.set_target(TARGET)
    n = ctl.iterations_total
    w = ctl.learner.Wa.copy()
    meta, arrays, digest = unpack_bundle(default_bundle_path().read_bytes())
    arrays = dict(arrays)
    arrays["a"] = arrays["a"] * (1.0 + 0.01 * np.random.default_rng(7).standard_normal(arrays["a"].shape))
    ctl.set_model(LearnedModel(meta, arrays, digest + "-perturbed"))
    assert ctl.model_swaps == 1 and ctl.iterations_total == n and np.array_equal(ctl.learner.Wa, w)
    assert ctl.policy_ok and not ctl._cache
    cycle(ctl, trim.state)
    assert ctl.iterations_total == n + 1
    flying = ctl.model
    with pytest.raises(MorphError):  # unusable here: refused, the old one flies
        ctl.set_model(BrokenModel())
    assert ctl.model_swaps == 1 and ctl.model is flying


def test_in_real_time_a_new_target_is_never_one_long_stall(trims):
    """Lockstep: the whole pre-convergence runs before the first command. Real time: a few iterations
    after each command, so setting a target does not hold the loop."""
    from autopilot.controllers.adp import REALTIME_PRE_ITERATIONS_PER_STEP

    lockstep = controller(trims)
    lockstep.set_target(TARGET)
    assert lockstep.pre_done == lockstep.settings.pre_iterations
    realtime = controller(trims)
    realtime.set_lockstep(False)
    realtime.set_target(TARGET)
    assert realtime.pre_done == 0
    cycle(realtime, realtime.x_e)
    assert realtime.pre_done == REALTIME_PRE_ITERATIONS_PER_STEP


def test_a_pre_convergence_taken_from_the_process_memo_flies_the_same_flight():
    """A campaign worker flies many ADP cells of one target: the second takes the first's pre-convergence
    from the memo, and flies bit for bit what it flies when it computes it."""
    from autopilot.controllers import adp
    from gcs_tools.scenarios.flight import fly
    from gcs_tools.scenarios.suites import load_scenario

    scenario = load_scenario("turbulence-moderate")
    adp._PRE_MEMO.clear()
    hits = adp.PRE_MEMO_HITS[0]
    computed = fly(scenario, "adp", 3, trajectory=True)  # seed 3: a dispersed start, the same target
    assert adp.PRE_MEMO_HITS[0] == hits and len(adp._PRE_MEMO) == 1
    other = fly(scenario, "adp", 4, trajectory=True)
    remembered = fly(scenario, "adp", 3, trajectory=True)
    assert adp.PRE_MEMO_HITS[0] == hits + 2  # both later flights took it
    assert other.trajectory["V_m_s"].tolist() != computed.trajectory["V_m_s"].tolist()  # another flight
    for name, column in computed.trajectory.items():
        assert np.array_equal(column, remembered.trajectory[name], equal_nan=True), name
    wall = {"pre_convergence_s", "solver"}  # wall-clock figures
    assert {k: v for k, v in computed.stats.items() if k not in wall} == {
        k: v for k, v in remembered.stats.items() if k not in wall
    }
    assert computed.metrics == remembered.metrics or all(
        (a == b) or (a != a and b != b) for a, b in zip(computed.metrics.values(), remembered.metrics.values())
    )


def test_a_pre_convergence_from_the_memo_leaves_the_controller_as_computing_it_does(trims):
    from autopilot.controllers import adp

    def made():
        ctl = controller(trims)
        ctl.set_target(TARGET)
        return ctl

    adp._PRE_MEMO.clear()
    hits = adp.PRE_MEMO_HITS[0]
    a, b = made(), made()
    assert adp.PRE_MEMO_HITS[0] == hits + 1
    for x, y in zip(a._weights(), b._weights()):
        assert np.array_equal(x, y)
    assert a.learner.iterations == b.learner.iterations > 0
    assert a.pre_done == b.pre_done and a.iterations_total == b.iterations_total
    assert a._be_first == b._be_first and list(a._be_recent) == list(b._be_recent)
    for x, y in zip(a.pre_experience.snapshot(), b.pre_experience.snapshot()):
        assert np.array_equal(x, y)
    assert a.policy_ok == b.policy_ok and np.array_equal(a._G_held, b._G_held)
