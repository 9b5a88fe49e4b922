"""The runtime learned model: row layouts, the interfaces others build on, span map and span estimate.

Checked against geometry, finite differences and the model's own definitions, not stored numbers.
"""

import math

import numpy as np
import pytest

from autopilot.learning.bundle import BundleError, pack_bundle, unpack_bundle
from autopilot.learning.daiml import DaimlConfig, export_arrays, train_daiml
from autopilot.learning.evaluate import adapt_with_span, score, spread
from autopilot.learning.model import LearnedModel, layout_of
from morph_core.longitudinal import drift

SPANS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
X_TRIM = np.array([40.0, 0.1257, 0.1257, 0.0, 5000.0])


def states(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [
            rng.uniform(32, 50, n),
            rng.uniform(0.0, 0.2, n),
            rng.uniform(-0.05, 0.3, n),
            rng.uniform(-0.1, 0.1, n),
            rng.uniform(4900, 5100, n),
        ]
    )


def synthetic(airframe, xi, n, seed):
    x = states(n, seed)
    y = np.array([drift(airframe, xs, xi) for xs in x])
    return {"x": x, "y": y, "xi": xi, "t": np.arange(n) * 0.01}


@pytest.fixture(scope="module")
def bundles(airframe):
    """(meta, arrays) of a short dynamic-rows training and of the paper preset."""
    data = [synthetic(airframe, xi, 500, i) for i, xi in enumerate(SPANS)]
    dyn = export_arrays(
        train_daiml(data, DaimlConfig(iterations=40, K=64, B=64, classifier_iterations=20, polish_iterations=10))
    )
    paper = export_arrays(
        train_daiml(data, DaimlConfig.preset("paper", iterations=20, K=64, B=64, classifier_iterations=10))
    )
    return dyn, paper


@pytest.fixture(scope="module")
def model(bundles):
    return LearnedModel(*bundles[0])


def test_default_layout_learns_the_dynamic_rows_and_takes_kinematics_from_geometry(model):
    assert model.learned_rows == (0, 1, 3) and model.kinematic_rows == (2, 4)
    assert model.p == 10 and model.n_a == 30 and model.a.shape == (6, 30)
    x = states(50, 1)
    f = model.drift(x, 0.3)
    assert np.array_equal(f[:, 2], x[:, 3])
    assert np.allclose(f[:, 4], x[:, 0] * np.sin(x[:, 2] - x[:, 1]), rtol=1e-15, atol=0)
    # Phi carries no a on the kinematic rows; on the learned rows Phi a is the drift
    for xs in x[:5]:
        P = model.Phi(xs)
        assert not P[[2, 4]].any()
        assert np.allclose((P @ model.a_at(0.3))[[0, 1, 3]], model.drift(xs, 0.3)[[0, 1, 3]], rtol=1e-12)


def test_paper_preset_is_the_papers_architecture(bundles):
    meta, arrays = bundles[1]
    m = LearnedModel(meta, arrays)
    assert m.learned_rows == (0, 1, 2, 3, 4) and m.kinematic_rows == () and m.p == 5 and m.a.shape == (6, 25)
    assert meta["phi_sizes"] == [5, 64, 64, 32, 5] and meta["config"]["gamma"] == 10.0
    assert meta["config"]["alpha"] == 0.1


def test_drift_shapes_and_f_as_flown_for_any_number_of_samples(model):
    x = states(7, 2)
    xi = np.linspace(0.1, 0.9, 7)
    batch = model.drift(x, xi)
    assert batch.shape == (7, 5)
    assert model.drift(x[3], xi[3]).shape == (5,)
    assert np.allclose(model.drift(x[3], xi[3]), batch[3], rtol=1e-14, atol=0)
    assert np.allclose(model.drift(x, 0.4), np.stack([model.drift(r, 0.4) for r in x]), rtol=1e-14)
    # the validator's and the learner's path: one sample, a 1-D state, no samples at all
    assert np.allclose(model.f_as_flown(x, xi), batch)
    assert model.f_as_flown(x[:1], xi[:1]).shape == (1, 5)
    assert np.allclose(model.f_as_flown(x[0], xi[0]), batch[:1])
    assert model.f_as_flown(np.zeros((0, 5)), np.zeros(0)).shape == (0, 5)
    with pytest.raises(ValueError):
        model.drift(x, xi[:3])


def test_span_derivative_and_state_jacobian_match_finite_differences(model):
    x = states(4, 3)
    d = model.drift_span_derivative(x, 0.35)
    fd = (model.drift(x, 0.35 + 1e-4) - model.drift(x, 0.35 - 1e-4)) / 2e-4
    assert np.allclose(d, fd, rtol=1e-7, atol=1e-9)
    assert not d[:, [2, 4]].any()
    # affine span map: d drift / d xi is Phi(x) a1 at every span
    assert np.allclose(model.drift_span_derivative(x, 0.9), d, rtol=1e-14)
    assert np.allclose(d[0], model.Phi(x[0]) @ model.a1, rtol=1e-12)
    step = 1e-6 * model.x_std
    for xs in x:
        J = model.drift_jacobian(xs, 0.35)
        fdj = np.column_stack(
            [
                (model.drift(xs + step[j] * np.eye(5)[j], 0.35) - model.drift(xs - step[j] * np.eye(5)[j], 0.35))
                / (2 * step[j])
                for j in range(5)
            ]
        )
        assert np.max(np.abs(J - fdj)) < 1e-6 * np.max(np.abs(fdj))


def test_span_map_is_the_least_squares_line_of_the_a_k(model):
    X = np.column_stack([np.ones(6), model.xi])
    coef = np.linalg.lstsq(X, model.a, rcond=None)[0]
    assert np.allclose(model.a_at(0.3), coef[0] + 0.3 * coef[1], rtol=1e-12)
    assert model.a_at(np.array([0.1, 0.7])).shape == (2, model.n_a)


def test_span_estimate_is_exact_on_the_models_own_drift_and_monotone(model):
    x = states(200, 4)
    grid = np.linspace(0.0, 1.0, 41)
    est = np.array([model.span_estimate(x, model.drift(x, xi)) for xi in grid])
    assert np.allclose(est, grid, atol=1e-9)  # any span, not only the trained six
    one = np.array([model.span_estimate(x[0], model.drift(x[0], xi)) for xi in grid])
    assert np.allclose(one, grid, atol=1e-8)  # one state is enough
    # continuous in a: along the segment between two coefficient vectors the estimate moves linearly
    a_lo, a_hi = model.a[1], model.a[4]
    path = [model.span_estimate(x, model.f(x, a_lo + t * (a_hi - a_lo))) for t in np.linspace(0, 1, 11)]
    assert np.allclose(np.diff(path, 2), 0.0, atol=1e-9) and path[-1] > path[0]


def test_interpolated_span_map_estimate_is_monotone_between_spans(bundles):
    meta, arrays = bundles[0]
    m = LearnedModel({**meta, "layout": {**meta["layout"], "span_map": "interpolate"}}, arrays)
    x = states(200, 5)
    for xi in np.linspace(0.0, 1.0, 21):
        assert m.span_estimate(x, m.drift(x, xi)) == pytest.approx(xi, abs=1e-7)
    assert np.array_equal(m.a_at(m.xi[2]), m.a[2])


def test_adaptation_on_the_span_line_finds_an_unseen_span_from_few_samples(model):
    x = states(1000, 6)
    y = model.drift(x, 0.37)
    for n in (5, 30, 1000):
        a, xi = adapt_with_span(model, x[spread(1000, n)], y[spread(1000, n)])
        assert xi == pytest.approx(0.37, abs=1e-3)
        assert np.max(np.abs(model.f(x, a) - y)) < 1e-3 * np.max(np.abs(y))
    a0, _ = adapt_with_span(model, np.zeros((0, 5)), np.zeros((0, 5)))  # no data: a point on the line
    assert np.all(np.isfinite(a0))


def test_adaptation_corrects_a_model_whose_aircraft_differs(model):
    """Data that leave the span line (an aircraft unlike the training data): the fitted a follows
    them, and the more samples the closer, while the line alone stays wrong."""
    x = states(3000, 8)
    rng = np.random.default_rng(8)
    a_true = model.a_at(0.4) + 0.3 * np.abs(model.a_at(0.4)).mean() * rng.standard_normal(model.n_a)
    y = model.f(x, a_true)
    late = slice(1500, None)
    err = lambda a: np.sqrt(((model.f(x[late], a) - y[late]) ** 2).mean(0))[[0, 1, 3]].max()
    e_line = min(err(model.a_at(xi)) for xi in np.linspace(0, 1, 101))
    # (this short training's features are small, so the default prior weight would dominate longer)
    e = [err(adapt_with_span(model, x[spread(1500, n)], y[spread(1500, n)], weight=1.0)[0]) for n in (5, 100, 1500)]
    assert e[2] < 0.05 * e_line and e[2] < e[1] < e[0] <= 1.05 * e_line, (e_line, e)


def test_scores_report_every_case(model, airframe):
    from autopilot.learning.model import input_matrix
    from morph_core.longitudinal import derivatives

    d = synthetic(airframe, 0.3, 3000, 9)
    rng = np.random.default_rng(9)
    d["u"] = np.column_stack([rng.uniform(-0.4, 0.0, 3000), rng.uniform(20, 80, 3000)])
    d["xdot"] = d["y"] + np.einsum("mij,mj->mi", input_matrix(airframe, d["x"]), d["u"])
    # the truth's x' with the inputs each row was formed with: y is the truth here
    truth = lambda x, U, xi: np.column_stack(derivatives(airframe, tuple(x.T), U[:, 0, 0], U[:, 0, 1], xi, lib=np))
    r = score(model, [d], truth=truth, airframe=airframe)
    s = r["spans"]["0.3"]
    assert [c["adapt_samples"] for c in s["by_samples"]] == [5, 10, 30, 100, 300]
    assert len(s["nrmse"]) == 5 and len(s["no_adaptation"]["nrmse"]) == 5
    assert s["floor"]["nrmse"] == pytest.approx([0.0] * 5, abs=1e-12)  # y is the truth here
    assert set(s["span_estimate"]) >= {"projection", "classifier"} and r["learned_rows"] == [0, 1, 3]
    assert r["summary"]["adapted"]["max"] >= r["summary"]["adapted"]["mean"]
    per_row = r["summary"]["per_row"]
    assert set(per_row) == {"V", "alpha", "q"} and per_row["q"]["adapted_max"] == pytest.approx(s["nrmse"][3])
    assert per_row["V"]["floor_max"] == pytest.approx(0.0, abs=1e-12) and per_row["V"]["ratio"] > 1e6


def test_older_bundle_without_a_layout_loads_as_the_papers_layout(bundles):
    meta, arrays = bundles[1]
    old = {k: v for k, v in meta.items() if k != "layout"}
    m = LearnedModel(*unpack_bundle(pack_bundle(old, arrays))[:2])
    assert m.legacy_layout and m.learned_rows == (0, 1, 2, 3, 4) and m.span_map == "interpolate"
    assert np.array_equal(m.a_at(m.xi[3]), m.a[3])
    x = states(3, 7)
    assert m.drift(x, 0.2).shape == (3, 5)


@pytest.mark.parametrize(
    "layout, match",
    [
        ({"version": 3, "learned_rows": [0, 1, 3], "features": 6}, "version 3.*regenerate it with: morph-gcs collect"),
        ({"version": 2, "learned_rows": [0, 1], "features": 6}, "learned rows \\[0, 1\\]"),
        ({"version": 2, "learned_rows": [3, 1, 0], "features": 6}, "learned rows"),
        ({"version": 2, "learned_rows": [0, 1, 3, 7], "features": 6}, "learned rows"),
        ({"version": 2, "learned_rows": "all", "features": 6}, "learned rows"),
        ({"version": 2, "learned_rows": [0, 1, 3], "features": 5}, "5 features, phi has 10"),
        ({"version": 2, "learned_rows": [0, 1, 3], "features": True}, "features"),
        ({"version": 2, "learned_rows": [0, 1, 3], "features": 6, "span_map": "spline"}, "span map"),
        ({"version": 2, "learned_rows": [0, 1, 2, 3, 4], "features": 10}, "shape"),
        ("rows 0 1 3", "table"),
    ],
)
def test_unknown_row_layouts_are_refused_with_the_reason(bundles, layout, match):
    meta, arrays = bundles[0]
    with pytest.raises(BundleError, match=match):
        LearnedModel(*unpack_bundle(pack_bundle({**meta, "layout": layout}, arrays))[:2])


def test_layoutless_bundle_must_be_the_paper_network(bundles):
    meta, arrays = bundles[0]
    old = {k: v for k, v in meta.items() if k != "layout"}
    with pytest.raises(BundleError, match="regenerate"):
        LearnedModel(old, arrays)
    assert layout_of({})["legacy"]


def test_hostile_arrays_are_refused(bundles):
    meta, arrays = bundles[0]
    for name, value in (
        ("xi", np.array([0.0, 0.0, 0.4, 0.6, 0.8, 1.0])),
        ("xi", np.array([0, 0.2, 0.4, 0.6, 0.8, 1.5])),
        ("norm.y_scale", np.array([1.0, -1.0, 1.0])),
        ("norm.y_scale", np.ones(5)),
        ("a", np.zeros((6, 25))),
        ("norm.x_std", np.zeros(5)),
        ("xi", np.array(0.5)),
        ("a", np.zeros(30)),
        ("xi", np.arange(6)),
        ("norm.x_mean", np.zeros((5, 1))),
    ):
        bad = {**arrays, name: value}
        with pytest.raises(BundleError):
            LearnedModel(meta, bad)
    with pytest.raises(BundleError, match="lacks"):
        LearnedModel(meta, {k: v for k, v in arrays.items() if k != "norm.x_std"})
    no_bias = {k: v for k, v in arrays.items() if k != "phi.1.bias"}
    with pytest.raises(BundleError, match="phi layer 1"):
        LearnedModel(meta, no_bias)
    assert math.isfinite(LearnedModel(meta, arrays).line_residual)


def test_hold_out_takes_every_fourth_leg_and_a_part_of_short_sorties():
    from autopilot.learning.evaluate import HOLD_OUT_BLOCK_S, HOLD_OUT_EVERY, hold_out

    t = np.concatenate([np.arange(0, 64, 0.01), np.arange(0, 9, 0.01)])  # a 64 s and a 9 s sortie
    sortie = np.concatenate([np.zeros(6400), np.ones(900)])
    d = {"t": t, "sortie": sortie, "x": np.zeros((len(t), 5)), "y": np.zeros((len(t), 5)), "xi": 0.2}
    trained, held = hold_out(d)
    assert len(trained["t"]) + len(held["t"]) == len(t)
    long_held = held["t"][held["sortie"] == 0]
    block = np.floor(long_held / HOLD_OUT_BLOCK_S).astype(int)
    assert np.all(block % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1) and len(long_held) == 1600
    short_held = held["t"][held["sortie"] == 1]  # 9 s < 4 blocks of 8 s: blocks of 2.25 s
    assert 200 <= len(short_held) <= 230 and short_held.min() >= 6.7
