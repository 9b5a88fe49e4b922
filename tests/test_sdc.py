"""SDC model of the learned dynamics (DESIGN section 6 steps 1-3 and 5).

Checked by residuals and against independent paths: LearnedModel.f / Phi / xi_estimate
and morph_core.longitudinal.control_matrix, complex-step derivatives of those.
"""

import cmath
import math

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers.sdc import SdcError, SdcModel, SdcProvider, build_manifold
from autopilot.learning.bundle import load_bundle
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.trim_cache import TrimCache
from morph_core.airframe import load_airframe
from morph_core.errors import MorphError
from morph_core.longitudinal import control_matrix

TARGET = (40.0, 5000.0, 0.2)  # V m/s, h m, xi: the paper's benchmark trim
X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper's initial state
BOX = np.array([5.0, 0.1, 0.1, 0.2, 20.0])  # half-widths of the random states about the trim
H_CS = 1e-30


@pytest.fixture(scope="module")
def model():
    return LearnedModel.from_file(default_bundle_path())


@pytest.fixture(scope="module")
def autopilot_airframe():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def trims(autopilot_airframe):
    return TrimCache(autopilot_airframe)


@pytest.fixture(scope="module")
def paper(model, autopilot_airframe, trims):
    s = SdcModel(model, autopilot_airframe, "paper")
    s.set_trim_point(trims.get(*TARGET).trim)
    return s


@pytest.fixture(scope="module")
def manifold(model, autopilot_airframe, trims):
    s = SdcModel(model, autopilot_airframe, "manifold")
    s.set_trim_point(trims.get(*TARGET).trim)
    return s


def states_near_trim(x_e, n, seed):
    rng = np.random.default_rng(seed)
    return x_e + rng.uniform(-1.0, 1.0, (n, 5)) * BOX


def f_reference(model, af, a, u_e, x_n):
    """The learned drift at a plus g(x_n) u_e, from the bundle's arrays and control_matrix, real or
    complex x_n: the network on the learned rows, theta' = q and h' = V sin(theta - alpha) on the others."""
    z = (np.asarray(x_n) - model.x_mean) / model.x_std
    last = len(model.phi_layers) - 1
    for i, (w, b) in enumerate(model.phi_layers):
        z = z @ w.T + b
        if i < last:
            z = np.tanh(z)
    lib = cmath if np.iscomplexobj(x_n) else math
    drift = np.zeros(5, dtype=z.dtype)
    drift[list(model.learned_rows)] = (a.reshape(len(model.learned_rows), model.p) @ z) * model.y_scale
    drift[2] = x_n[3] if 2 in model.kinematic_rows else drift[2]
    drift[4] = x_n[0] * lib.sin(x_n[2] - x_n[1]) if 4 in model.kinematic_rows else drift[4]
    return drift + np.array(control_matrix(af, list(x_n), lib)) @ u_e


def complex_step_jacobian(fun, x_n):
    cols = []
    for j in range(5):
        xc = np.asarray(x_n, dtype=complex)
        xc[j] += 1j * H_CS
        cols.append(fun(xc).imag / H_CS)
    return np.column_stack(cols)


def test_protocol(paper, manifold, model):
    assert isinstance(paper, SdcProvider) and isinstance(manifold, SdcProvider)
    assert paper.m_a == model.n_a and manifold.m_a == manifold.manifold.rank


def test_trim_correction_makes_the_airframe_trim_an_equilibrium(paper, model, autopilot_airframe):
    tr = paper.trim
    # the learned model with the reference a misses the airframe trim by little, but not by nothing
    assert 1e-6 < np.max(np.abs(tr.residual_ref)) < 1e-2
    scale = np.max(np.abs(np.array(control_matrix(autopilot_airframe, tr.x_e)) @ tr.u_e))
    assert np.max(np.abs(tr.residual_e)) < 1e-13 * scale
    assert np.max(np.abs(f_reference(model, autopilot_airframe, tr.a_e, tr.u_e, tr.x_e))) < 1e-12 * scale
    assert np.max(np.abs(paper.at(tr.x_e).F)) < 1e-12 * scale
    # minimum-norm: the correction is the pseudo-inverse solution of Phi(x_e) da = -residual
    da = np.linalg.pinv(model.Phi(tr.x_e)) @ -tr.residual_ref
    assert np.allclose(tr.a_e - tr.a_ref, da, rtol=1e-9, atol=1e-12)
    assert tr.correction_norm == pytest.approx(np.linalg.norm(da), rel=1e-9)


def test_weighted_correction_is_the_weighted_minimum(model, autopilot_airframe, trims):
    w = np.linspace(1.0, 5.0, model.n_a)
    s = SdcModel(model, autopilot_airframe, "manifold", a_weight=w)
    tr = s.set_trim_point(trims.get(*TARGET).trim)
    assert np.max(np.abs(tr.residual_e)) < 1e-12
    # min sum w da^2 s.t. Phi da = -r  <=>  da = W^-1 Phi^T (Phi W^-1 Phi^T)^-1 (-r), on the learned rows
    rows = list(model.learned_rows)
    P, winv = model.Phi(tr.x_e)[rows], np.diag(1.0 / w)
    da = winv @ P.T @ np.linalg.solve(P @ winv @ P.T, -tr.residual_ref[rows])
    assert np.allclose(tr.a_e - tr.a_ref, da, rtol=1e-9, atol=1e-12)


def test_a_of_the_trim_span_is_the_models_span_map(paper, model):
    for xi in (0.0, 0.2, 0.3, 0.55, 1.0):
        assert np.array_equal(paper.a_of_span(xi), model.a_at(xi))
    assert model.span_map == "affine"  # the shipped model: the line through its a_k
    assert np.allclose(paper.a_of_span(0.3), 0.5 * (model.a_at(0.2) + model.a_at(0.4)), rtol=1e-12)


def test_A_times_x_equals_F_near_trim(paper, manifold, model, autopilot_airframe):
    tr = paper.trim
    for x_n in states_near_trim(tr.x_e, 60, seed=1):
        for s in (paper, manifold):
            pt = s.at(x_n)
            F_ref = f_reference(model, autopilot_airframe, tr.a_e, tr.u_e, x_n)
            assert np.allclose(pt.x, x_n - tr.x_e, rtol=0, atol=0)
            assert np.linalg.norm(pt.F - F_ref) <= 1e-12 * np.linalg.norm(F_ref)
            assert np.linalg.norm(pt.A @ pt.x - pt.F) <= 1e-10 * np.linalg.norm(pt.F)


def hybrid_reference(model, af, a, u_e, x_n):
    """The learned F with theta' = q and h' = V sin(theta - alpha) from geometry (whatever the model learns)."""
    F = f_reference(model, af, a, u_e, x_n)
    lib = cmath if np.iscomplexobj(x_n) else math
    F[2] = x_n[3]
    F[4] = x_n[0] * lib.sin(x_n[2] - x_n[1])
    return F


def test_known_kinematics_replace_the_learned_rows_exactly(model, autopilot_airframe, trims):
    s = SdcModel(model, autopilot_airframe, "manifold")  # kinematics="known" by default
    tr = s.set_trim_point(trims.get(*TARGET).trim)
    J = complex_step_jacobian(lambda x: hybrid_reference(model, autopilot_airframe, tr.a_e, tr.u_e, x), tr.x_e)
    assert np.max(np.abs(s.at(tr.x_e).A - J)) < 1e-10 * np.max(np.abs(J))
    assert np.allclose(J[4], [0.0, -40.0, 40.0, 0.0, 0.0], atol=1e-9)  # level trim at 40 m/s
    for x_n in states_near_trim(tr.x_e, 30, seed=4):
        pt = s.at(x_n)
        F_ref = hybrid_reference(model, autopilot_airframe, tr.a_e, tr.u_e, x_n)
        assert np.linalg.norm(pt.F - F_ref) <= 1e-12 * np.linalg.norm(F_ref)
        assert np.linalg.norm(pt.A @ pt.x - pt.F) <= 1e-10 * np.linalg.norm(pt.F)
        assert not pt.Ba[[2, 4]].any(), "the morphing player cannot act on kinematics"
    with pytest.raises(SdcError, match="kinematics"):
        SdcModel(model, autopilot_airframe, "manifold", kinematics="guessed")
    with pytest.raises(SdcError, match="does not learn"):  # nothing learned to keep
        SdcModel(model, autopilot_airframe, "manifold", kinematics="learned")


def test_A_at_trim_is_the_jacobian_of_F(paper, model, autopilot_airframe):
    tr = paper.trim
    J = complex_step_jacobian(lambda x: f_reference(model, autopilot_airframe, tr.a_e, tr.u_e, x), tr.x_e)
    assert np.max(np.abs(paper.at(tr.x_e).A - J)) < 1e-10 * np.max(np.abs(J))
    # a displacement too small for the rank-one term: A is still the Jacobian
    tiny = tr.x_e + 1e-9 * model.x_std * np.array([1.0, -1.0, 0.5, 0.3, -0.2])
    assert np.max(np.abs(paper.at(tiny).A - J)) < 1e-7 * np.max(np.abs(J))


def test_A_is_the_line_integral_of_the_jacobian(paper, model, autopilot_airframe):
    """The rank-one term makes A x = F for any A; this checks that A is the integral itself."""
    tr = paper.trim
    fun = lambda x: f_reference(model, autopilot_airframe, tr.a_e, tr.u_e, x)
    t, w = np.polynomial.legendre.leggauss(20)
    for x_n in (tr.x_e + 0.5 * (X0 - tr.x_e), X0):
        x = x_n - tr.x_e
        A_ref = sum(0.5 * wk * complex_step_jacobian(fun, tr.x_e + 0.5 * (tk + 1.0) * x) for tk, wk in zip(t, w))
        assert np.linalg.norm(paper.at(x_n).A - A_ref) < 1e-6 * np.linalg.norm(A_ref)


def test_network_jacobian_matches_finite_differences(paper, model):
    tr = paper.trim
    step = 1e-6 * model.x_std
    rows = list(model.learned_rows)
    for x_n in states_near_trim(tr.x_e, 5, seed=2):
        J = paper.network_jacobian(x_n, tr.a_e)
        fd = np.column_stack(
            [
                (model.f(x_n + step[j] * np.eye(5)[j], tr.a_e) - model.f(x_n - step[j] * np.eye(5)[j], tr.a_e))
                / (2 * step[j])
                for j in range(5)
            ]
        )
        assert np.max(np.abs(J[rows] - fd[rows])) < 1e-6 * np.max(np.abs(fd[rows]))
        assert not J[list(model.kinematic_rows)].any()
        # the model's own Jacobian (what a trim solver would use) agrees on every row
        assert np.max(np.abs(model.drift_jacobian(x_n, 0.2) - fd_drift(model, x_n, 0.2))) < 1e-6 * np.max(np.abs(fd))
    assert np.allclose(paper.features(x_n), model.features(x_n), rtol=1e-12, atol=1e-12)


def fd_drift(model, x_n, xi):
    step = 1e-6 * model.x_std
    return np.column_stack(
        [
            (model.drift(x_n + step[j] * np.eye(5)[j], xi) - model.drift(x_n - step[j] * np.eye(5)[j], xi))
            / (2 * step[j])
            for j in range(5)
        ]
    )


def test_Bu_is_g_and_Ba_is_Phi(paper, manifold, model, autopilot_airframe):
    D = manifold.manifold.D
    for x_n in states_near_trim(paper.trim.x_e, 10, seed=3):
        g = np.array(control_matrix(autopilot_airframe, x_n))
        pp, pm = paper.at(x_n), manifold.at(x_n)
        assert np.allclose(pp.Bu, g, rtol=1e-13, atol=0) and np.array_equal(pp.Bu == 0, g == 0)
        assert np.allclose(pp.Ba, model.Phi(x_n), rtol=1e-12, atol=1e-14)
        assert np.allclose(pm.Ba, model.Phi(x_n) @ D, rtol=1e-12, atol=1e-14)
        assert pm.Ba.shape == (5, manifold.m_a)


def test_manifold_directions_and_span_map(manifold, model):
    mf = manifold.manifold
    assert np.allclose(mf.D.T @ mf.D, np.eye(mf.rank), atol=1e-12)
    assert np.all(np.diff(mf.singular_values) <= 0)
    assert mf.variance_kept >= 0.99 or mf.rank == 3
    order = np.argsort(model.xi)
    assert np.allclose(mf.c_k, (model.a[order] - model.a.mean(0)) @ mf.D, atol=1e-12)
    # the least-squares map reproduces the six spans within 0.005 (0.5 % of the range) ...
    for c, xi in zip(mf.c_k, mf.xi_k):
        assert abs(mf.xi_of(c) - xi) < 5e-3
    # ... and predicts an interior span left out of its fit within 0.05
    assert np.all(mf.leave_one_out < 0.05)
    poly = build_manifold(model.a, model.xi, rank=mf.rank, span_map="polyline")
    for c, xi in zip(poly.c_k, poly.xi_k):
        assert abs(poly.xi_of(c) - xi) < 1e-12
    # each coordinate grows with the span
    assert np.all(((mf.c_k - mf.c_k.mean(0)) * (mf.xi_k - mf.xi_k.mean())[:, None]).sum(0) > 0)


def test_manifold_coordinates_are_signed_to_grow_with_span():
    """The SVD's signs are arbitrary: every coordinate is flipped to correlate positively with xi."""
    xi = np.linspace(0.0, 1.0, 6)
    rng = np.random.default_rng(0)
    a_k = (
        rng.standard_normal(25)
        + np.outer(xi, rng.standard_normal(25))
        + 0.3 * np.outer(np.cos(3.0 * xi), rng.standard_normal(25))
    )
    mf = build_manifold(a_k, xi, rank=2)
    assert np.allclose(mf.D.T @ mf.D, np.eye(2), atol=1e-12)
    assert np.all(((mf.c_k - mf.c_k.mean(0)) * (xi - xi.mean())[:, None]).sum(0) > 0)
    assert np.allclose(mf.c_k, (a_k - a_k.mean(0)) @ mf.D, atol=1e-12)


def test_span_command_at_equilibrium_is_the_trim_span(paper, manifold):
    xi_e = paper.trim.xi_e
    assert paper.span_command(paper.trim.x_e, np.zeros(paper.m_a)) == pytest.approx(xi_e, abs=1e-12)
    assert manifold.span_command(manifold.trim.x_e, np.zeros(manifold.m_a)) == pytest.approx(xi_e, abs=1e-12)
    # with delta = 0 the paper command is xi_e at any state, not the estimator's reading of a_e there
    x_n = paper.trim.x_e + np.array([-3.0, 0.04, 0.02, 0.05, -8.0])
    paper.at(x_n)
    assert paper.span_command(x_n, np.zeros(paper.m_a)) == pytest.approx(xi_e, abs=1e-12)


def test_bias_removal_between_spans(model, autopilot_airframe, trims):
    """Off the six trained spans the classifier misreads a_e; bias removal keeps the command at xi_e."""
    trim = trims.get(40.0, 5000.0, 0.3).trim
    on = SdcModel(model, autopilot_airframe, "paper", span_estimator="classifier")
    off = SdcModel(model, autopilot_airframe, "paper", bias_removal=False, span_estimator="classifier")
    tr = on.set_trim_point(trim)
    off.set_trim_point(trim)
    zero = np.zeros(on.m_a)
    assert on.span_command(trim.state, zero) == pytest.approx(0.3, abs=1e-12)
    raw = off.span_command(trim.state, zero)
    assert raw == pytest.approx(tr.xi_hat_e, abs=1e-12)
    assert raw == pytest.approx(model.xi_estimate(model.f(trim.state, tr.a_e), trim.state), abs=1e-12)
    # the projection reads the trim span of a_ref exactly, and a_e (the trim correction) nearly
    proj = SdcModel(model, autopilot_airframe, "paper", bias_removal=False)
    tp = proj.set_trim_point(trim)
    assert tp.xi_proj_ref == pytest.approx(0.3, abs=1e-9)
    assert proj.span_command(trim.state, zero) == pytest.approx(tp.xi_proj_e, abs=1e-12)
    assert abs(tp.xi_proj_e - 0.3) < 0.02
    m = SdcModel(model, autopilot_airframe, "manifold")
    m.set_trim_point(trim)
    assert m.span_command(trim.state, np.zeros(m.m_a)) == pytest.approx(0.3, abs=1e-12)


def test_span_command_follows_the_classifier_and_the_manifold(paper, manifold, model, autopilot_airframe, trims):
    tr = paper.trim
    x_n = tr.x_e + np.array([2.0, -0.03, 0.01, -0.04, 5.0])
    delta = 0.05 * np.random.default_rng(4).standard_normal(paper.m_a)
    clip = lambda v: min(max(v, 0.0), 1.0)
    est = lambda a: model.xi_estimate(model.f(x_n, a), x_n)
    raw = SdcModel(model, autopilot_airframe, "paper", bias_removal=False, span_estimator="classifier")
    raw.set_trim_point(trims.get(*TARGET).trim)
    assert raw.span_command(x_n, delta) == pytest.approx(clip(est(tr.a_e + delta)), abs=1e-12)
    cls = SdcModel(model, autopilot_airframe, "paper", span_estimator="classifier")
    cls.set_trim_point(trims.get(*TARGET).trim)
    assert cls.span_command(x_n, delta) == pytest.approx(clip(tr.xi_e + est(tr.a_e + delta) - est(tr.a_e)), abs=1e-12)
    # the default, the projection, equals the model's span estimate at x_n (one state), and is linear in delta
    proj = lambda a: model.span_estimate(x_n, model.f(x_n, a))
    want = tr.xi_e + proj(tr.a_e + delta) - proj(tr.a_e)
    assert paper.span_command(x_n, delta) == pytest.approx(clip(want), abs=1e-9)
    half = paper.span_command(x_n, 0.5 * delta)
    assert half - tr.xi_e == pytest.approx(0.5 * (paper.span_command(x_n, delta) - tr.xi_e), abs=1e-9)
    # the cached features of the last at() and fresh ones give the same command
    paper.at(x_n)
    assert paper.span_command(x_n, delta) == pytest.approx(clip(want), abs=1e-9)
    mf = manifold.manifold
    dc = np.array([0.3] + [0.0] * (mf.rank - 1))
    want = tr.xi_e + mf.xi_of(manifold.trim.c_ref + dc) - mf.xi_of(manifold.trim.c_ref)
    assert manifold.span_command(x_n, dc) == pytest.approx(want, abs=1e-12)
    assert manifold.span_command(x_n, 1e3 * dc) == 1.0 and manifold.span_command(x_n, -1e3 * dc) == 0.0
    assert np.allclose(manifold.a_of(dc), manifold.trim.a_e + mf.D @ dc)


def test_bad_inputs_raise_the_projects_error(model, autopilot_airframe, paper):
    def raises(fn, *args, **kw):
        with pytest.raises(SdcError) as err:
            fn(*args, **kw)
        assert isinstance(err.value, MorphError) and str(err.value)

    raises(SdcModel, model, autopilot_airframe, "coordinated")
    raises(SdcModel, model, autopilot_airframe, "paper", nodes=0)
    raises(SdcModel, model, autopilot_airframe, "manifold", rank=9)
    raises(SdcModel, model, autopilot_airframe, "manifold", span_map="spline")
    meta, arrays, _ = load_bundle(default_bundle_path())
    bare = LearnedModel(meta, {k: v for k, v in arrays.items() if not k.startswith("rho.")})
    raises(SdcModel, bare, autopilot_airframe, "paper", span_estimator="classifier")
    raises(SdcModel, model, autopilot_airframe, "paper", span_estimator="psychic")
    SdcModel(bare, autopilot_airframe, "paper")  # the projection needs none
    no_classifier = SdcModel(bare, autopilot_airframe, "manifold")  # manifold mode needs none
    raises(no_classifier.at, paper.trim.x_e)  # no trim set yet
    tr = no_classifier.set_trim(paper.trim.x_e, paper.trim.u_e, 0.2)
    assert np.isnan(tr.xi_hat_e)
    for bad in (
        [np.nan, 0.1, 0.1, 0.0, 5000.0],
        [40.0, 0.1, np.inf, 0.0, 5000.0],
        [40.0, 0.1, 0.1, 0.0],
        [-1.0, 0.1, 0.1, 0.0, 5000.0],
        [40.0, 0.1, 0.1, 0.0, 1e6],
        ["fast", 0.1, 0.1, 0.0, 5000.0],
    ):
        raises(paper.at, bad)
    raises(paper.span_command, [np.nan, 0.1, 0.1, 0.0, 5000.0], np.zeros(paper.m_a))
    raises(paper.span_command, paper.trim.x_e, np.zeros(3))
    raises(paper.span_command, paper.trim.x_e, np.full(paper.m_a, np.nan))
    raises(paper.set_trim, paper.trim.x_e, paper.trim.u_e, 1.5)
    raises(paper.set_trim, paper.trim.x_e, [np.nan, 40.0], 0.2)
    raises(paper.set_trim, paper.trim.x_e[:4], paper.trim.u_e, 0.2)
    # a refused trim leaves the previous one in place
    assert paper.trim.xi_e == TARGET[2]
