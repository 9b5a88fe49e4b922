"""The control-effectiveness residual: a learned g for the rows the model learns, used as B_u everywhere.

Checked against the airframe equations of a variant whose thrust, mass and elevator derivatives differ
from the file's, against the full least squares, and between the numpy and the compiled paths.
"""

import math

import numpy as np
import pytest
import torch

from autopilot.learning.bundle import BundleError, pack_bundle, unpack_bundle
from autopilot.learning.daiml import DaimlConfig, _solve_with_residual, export_arrays, train_daiml
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.evaluate import adapt, adapt_span_map, span_basis
from autopilot.learning.model import G_TERMS, LearnedModel, g_regressors, input_matrix, scaled_airframe
from morph_core.longitudinal import control_matrix, derivatives, drift
from morph_core.perturb import apply_factors

SPANS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
C_TRUE = np.array([0.06, 0.15, -0.08])  # thrust/mass, elevator lift, elevator moment


def variant(airframe):
    """The file with thrust x 1.06, CLde x 1.15, CMde x 0.92: its g is the file's with C_TRUE, exactly."""
    from dataclasses import replace

    af = apply_factors(airframe, {}, 1.0, "variant")
    return replace(scaled_airframe(af, C_TRUE), name="variant")


def flights(airframe, truth, n, seed):
    """States over the envelope, random inputs, y = x'_truth - g_file u (what collect records)."""
    rng = np.random.default_rng(seed)
    out = []
    for xi in SPANS:
        x = np.column_stack(
            [
                rng.uniform(32, 50, n),
                rng.uniform(0.0, 0.2, n),
                rng.uniform(-0.05, 0.3, n),
                rng.uniform(-0.1, 0.1, n),
                rng.uniform(4900, 5100, n),
            ]
        )
        u = np.column_stack([rng.uniform(-0.5, 0.0, n), rng.uniform(20, 80, n)])
        xdot = np.column_stack(derivatives(truth, tuple(x.T), u[:, 0], u[:, 1], xi, lib=np))
        y = xdot - np.einsum("mij,mj->mi", input_matrix(airframe, x), u)
        out.append({"x": x, "u": u, "y": y, "xdot": xdot, "xi": xi, "t": np.arange(n) * 0.01})
    return out


def test_the_scaled_airframe_has_the_files_g_times_the_factors_and_the_same_drift(airframe):
    af = scaled_airframe(airframe, C_TRUE)
    x = (41.0, 0.12, 0.13, 0.02, 5200.0)
    g0, g1 = np.array(control_matrix(airframe, x)), np.array(control_matrix(af, x))
    factors = np.array([[1.0, 1 + C_TRUE[0]], [1 + C_TRUE[1], 1 + C_TRUE[0]], [1, 1], [1 + C_TRUE[2], 1], [1, 1]])
    assert np.allclose(g1, g0 * factors, rtol=1e-14, atol=0)
    assert drift(af, x, 0.3) == drift(airframe, x, 0.3)
    assert scaled_airframe(airframe, np.zeros(3)) is airframe


def test_the_residual_regressors_reproduce_the_g_difference(airframe):
    rng = np.random.default_rng(3)
    x = np.column_stack(
        [
            rng.uniform(32, 50, 20),
            rng.uniform(0, 0.2, 20),
            rng.uniform(0, 0.2, 20),
            np.zeros(20),
            rng.uniform(4900, 5100, 20),
        ]
    )
    u = np.column_stack([rng.uniform(-0.4, 0, 20), rng.uniform(20, 80, 20)])
    diff = np.einsum("mij,mj->mi", input_matrix(scaled_airframe(airframe, C_TRUE), x) - input_matrix(airframe, x), u)
    assert np.allclose(g_regressors(input_matrix(airframe, x), u) @ C_TRUE, diff, rtol=1e-12, atol=1e-15)


def test_the_joint_solve_equals_the_full_least_squares():
    """W and c from the Schur complement = the plain normal equations of [I (x) phi, Z] (ridge on both)."""
    rng = np.random.default_rng(0)
    K, p, n_r, T, ridge = 60, 4, 3, 3, 0.2
    phi = rng.standard_normal((K, p))
    Z = rng.standard_normal((K, n_r, T))
    Y = rng.standard_normal((K, n_r))
    t = lambda a: torch.tensor(a)
    G = t(phi.T @ phi + ridge * np.eye(p))
    W, c = _solve_with_residual(
        G,
        t(phi.T @ Y),
        t(np.einsum("kq,krt->qrt", phi, Z)),
        t(np.einsum("krt,krs->ts", Z, Z)),
        t(np.einsum("krt,kr->t", Z, Y)),
        ridge,
    )
    D = np.zeros((K * n_r, n_r * p + T))
    for j in range(n_r):
        D[j::n_r, j * p : (j + 1) * p] = phi
        D[j::n_r, n_r * p :] = Z[:, j, :]
    full = np.linalg.solve(D.T @ D + ridge * np.eye(n_r * p + T), D.T @ Y.reshape(-1))
    assert np.allclose(W.numpy().T.reshape(-1), full[: n_r * p], atol=1e-10)
    assert np.allclose(c.numpy(), full[n_r * p :], atol=1e-10)


@pytest.fixture(scope="module")
def learned(airframe):
    """A short training on flights of the variant, with inputs: (model, datasets)."""
    truth = variant(airframe)
    data = flights(airframe, truth, 800, 1)
    res = train_daiml(
        data,
        DaimlConfig(iterations=200, K=128, B=128, classifier_iterations=0, polish_iterations=60),
        airframe=airframe,
    )
    return LearnedModel(*export_arrays(res)), data


def test_training_learns_the_residual_of_a_variant(learned):
    model, _ = learned
    assert model.learns_g and model.meta["layout"]["g_terms"] == list(G_TERMS)
    assert np.allclose(model.g_residual, C_TRUE, atol=0.02), model.g_residual


def test_without_inputs_or_in_the_paper_preset_no_residual_is_learned(airframe):
    data = [{k: v for k, v in d.items() if k != "u"} for d in flights(airframe, airframe, 200, 2)]
    res = train_daiml(data, DaimlConfig(iterations=5, K=32, B=32, classifier_iterations=0, polish_iterations=0))
    assert res.g_residual is None and "g.residual" not in export_arrays(res)[1]
    paper = train_daiml(
        flights(airframe, airframe, 200, 2),
        DaimlConfig.preset("paper", iterations=5, K=32, B=32, classifier_iterations=0),
    )
    assert paper.g_residual is None
    m = LearnedModel(*export_arrays(paper))
    assert not m.learns_g and np.all(m.g_residual == 0) and m.control_airframe(airframe) is airframe


def test_adaptation_recovers_a_changed_residual(learned, airframe):
    """Samples made by the model itself with another c: the fit finds that c (the prior pulls little)."""
    model, data = learned
    c_new = model.g_residual + np.array([0.05, -0.04, 0.03])
    d = data[2]
    y = model.f(d["x"], model.a_at(d["xi"])) + g_regressors(input_matrix(airframe, d["x"]), d["u"]) @ c_new
    fit = adapt(model, d["x"], y, d["u"], airframe, weight=1e-3)
    assert np.allclose(fit.c, c_new, atol=1e-4)
    theta, c = adapt_span_map(model, d["x"], y, np.full(len(y), d["xi"]), d["u"], airframe, weight=1e-3)
    assert np.allclose(c, c_new, atol=1e-3)
    # without inputs the bundle's c stays
    assert np.array_equal(adapt(model, d["x"], y).c, model.g_residual)


def test_the_span_map_refit_follows_samples_at_moving_spans(learned, airframe):
    """Samples from a shifted span line at spans spread over 0..1 (a moving span): the refit finds the line."""
    model, data = learned
    rng = np.random.default_rng(5)
    x = np.vstack([d["x"][:300] for d in data])
    u = np.vstack([d["u"][:300] for d in data])
    xi = rng.uniform(0, 1, len(x))
    theta_true = np.stack([model.a0 * 1.02 + 0.01, model.a1 * 0.97])
    a = span_basis(model, xi) @ theta_true
    y = model.f(x, a) + g_regressors(input_matrix(airframe, x), u) @ model.g_residual
    theta, c = adapt_span_map(model, x, y, xi, u, airframe, weight=1e-4)
    assert np.allclose(theta, theta_true, atol=1e-3 * np.abs(theta_true).max())
    assert np.allclose(c, model.g_residual, atol=1e-4)


def test_old_bundles_load_with_a_zero_residual_and_bad_residuals_are_refused(learned):
    old = (
        LearnedModel.from_file(default_bundle_path())
        if "g.residual" not in unpack_bundle(default_bundle_path().read_bytes())[1]
        else None
    )
    if old is not None:
        assert not old.learns_g and np.all(old.g_residual == 0)
    model, _ = learned
    meta, arrays = model.meta, model.arrays
    for bad, why in (
        (np.array([0.1, 0.2]), "must be 3 floats"),
        (np.array([0.1, 0.95, 0.0]), "within"),
        (np.array([0.1, -1.5, 0.0]), "within"),
    ):
        with pytest.raises(BundleError, match=why):
            LearnedModel(*unpack_bundle(pack_bundle(meta, {**arrays, "g.residual": bad}))[:2])
    no_array = {k: v for k, v in arrays.items() if k != "g.residual"}
    with pytest.raises(BundleError, match="disagree"):
        LearnedModel(meta, no_array)
    with pytest.raises(BundleError, match="unknown g residual terms"):
        LearnedModel({**meta, "layout": {**meta["layout"], "g_terms": ["thrust"]}}, arrays)


def test_sdc_takes_the_learned_g_as_B_u_on_both_paths(learned, airframe, monkeypatch):
    from autopilot.controllers import sdc as sdc_mod
    from morph_core import kernels

    model, _ = learned
    gaf = model.control_airframe(airframe)
    x_e, u_e = np.array([40.0, 0.1257, 0.1257, 0.0, 5000.0]), np.array([-0.289, 42.6])
    x_n = x_e + np.array([1.5, 0.01, -0.02, 0.03, 8.0])
    points = {}
    for compiled in (False, True):
        monkeypatch.setattr(kernels, "enabled", lambda c=compiled: c)
        s = sdc_mod.SdcModel(model, airframe, "manifold")
        assert (s.kernel is not None) == compiled
        s.set_trim(x_e, u_e, 0.2)
        points[compiled] = s.at(x_n)
        p = points[compiled]
        assert np.allclose(p.Bu, np.array(control_matrix(gaf, x_n)), rtol=1e-12, atol=1e-14)
        assert np.allclose(p.A @ p.x, p.F, atol=1e-9)
        # F is the learned model's x' with a_e and u_e: the drift plus the learned g u_e, zero at the trim
        F_direct = (
            model.f(x_n, s.trim.a_e)
            + np.array(control_matrix(gaf, x_n)) @ u_e
            - (model.f(x_e, s.trim.a_e) + np.array(control_matrix(gaf, x_e)) @ u_e)
        )
        assert np.allclose(p.F[[0, 1, 3]], F_direct[[0, 1, 3]], atol=1e-9)
    assert np.allclose(points[True].A, points[False].A, rtol=1e-9, atol=1e-9)
    assert np.allclose(points[True].Bu, points[False].Bu, rtol=1e-12, atol=1e-14)


def test_the_learned_trim_uses_the_learned_g(learned, airframe):
    from autopilot.learned_trim import learned_linearize

    model, _ = learned
    lin = learned_linearize(model, airframe, 40.0, 5000.0, 0.2)
    x, u = np.array(lin.trim.state), np.array(lin.trim.inputs)
    g = np.array(control_matrix(model.control_airframe(airframe), x))
    assert np.allclose(lin.B, g, rtol=1e-12)
    res = model.drift(x, 0.2) + g @ u
    assert np.max(np.abs(res[[0, 1, 3]])) < 1e-9
    # with the file's g the residual would not vanish: the residual moved the trim
    assert np.max(np.abs((model.drift(x, 0.2) + np.array(control_matrix(airframe, x)) @ u)[[0, 1, 3]])) > 1e-4


def test_the_adp_model_flies_the_learned_g(learned, airframe):
    from autopilot.controllers.adp_model import LearnedAdpModel

    model, _ = learned
    X = np.array([[40.0, 0.12, 0.12, 0.0, 5000.0], [45.0, 0.08, 0.1, 0.02, 5100.0]])
    G = LearnedAdpModel(model, airframe).control_matrix(X)
    assert np.allclose(G, input_matrix(model.control_airframe(airframe), X), rtol=1e-12)
    assert not math.isclose(G[0, 1, 0], input_matrix(airframe, X)[0, 1, 0])
