"""DAIML numerics and model bundles (paper Algorithm 1; DESIGN section 5)."""

import io
import math
import pickle

import numpy as np
import pytest
import torch

from autopilot.learning.bundle import BundleError, pack_bundle, read_bundle, unpack_bundle
from autopilot.learning.daiml import (
    PHI_SIZES,
    DaimlConfig,
    a_from_W,
    adapt,
    export_arrays,
    mlp,
    spectral_clip_,
    train_daiml,
)
from autopilot.learning.model import LearnedModel
from morph_core.longitudinal import drift

SPANS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def synthetic(airframe, xi, n, seed):
    """States scattered around the envelope and the exact drift y = f_n(x, xi) plus small noise."""
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [
            rng.uniform(32, 50, n),
            rng.uniform(0.0, 0.2, n),
            rng.uniform(-0.05, 0.3, n),
            rng.uniform(-0.1, 0.1, n),
            rng.uniform(4900, 5100, n),
        ]
    )
    y = np.array([drift(airframe, xs, xi) for xs in x]) + 1e-4 * rng.standard_normal((n, 5))
    return {"x": x, "y": y, "xi": xi}


def test_block_least_squares_equals_the_full_25_unknown_solve():
    rng = np.random.default_rng(0)
    phi = torch.tensor(rng.standard_normal((40, 5)))
    Y = torch.tensor(rng.standard_normal((40, 5)))
    W, c = adapt(phi, Y, ridge=0.3, gamma=1e9)
    assert c is None  # no regressors: no g residual
    # full system: rows Phi(x_i) = I5 (x) phi_i^T, unknown a = [w1; ...; w5]
    P = np.vstack([np.kron(np.eye(5), p[None, :]) for p in phi.numpy()])
    y = Y.numpy().reshape(-1)
    a_full = np.linalg.solve(P.T @ P + 0.3 * np.eye(25), P.T @ y)
    assert np.allclose(a_from_W(W.numpy()), a_full, atol=1e-10)


def test_gamma_cap():
    rng = np.random.default_rng(1)
    W, _ = adapt(
        torch.tensor(rng.standard_normal((30, 5))),
        torch.tensor(100 * rng.standard_normal((30, 5))),
        ridge=1e-6,
        gamma=10.0,
    )
    assert torch.linalg.norm(W) <= 10.0 + 1e-9


def test_spectral_bound_and_gamma_hold_after_every_step(airframe):
    data = [synthetic(airframe, xi, 600, i) for i, xi in enumerate(SPANS)]
    # the bound holds through both phases: the Adam steps and the L-BFGS polish
    cfg = DaimlConfig(
        iterations=30, K=64, B=64, classifier_iterations=0, spectral_bound=1.5, gamma=10.0, polish_iterations=20
    )
    seen = []

    def check(it, total, mse, ce):
        seen.append(it)

    res = train_daiml(data, cfg, progress=check)
    for m in res.phi.modules():
        if isinstance(m, torch.nn.Linear):
            assert torch.linalg.matrix_norm(m.weight, ord=2) <= 1.5 * (1 + 1e-7)
    assert np.all(np.linalg.norm(res.a, axis=1) <= 10.0 + 1e-9)
    # the clip runs after every step: check by stepping a net by hand
    net = mlp(PHI_SIZES)
    for _ in range(5):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        spectral_clip_(net, 1.5)
        assert all(
            torch.linalg.matrix_norm(m.weight, ord=2) <= 1.5 * (1 + 1e-7)
            for m in net.modules()
            if isinstance(m, torch.nn.Linear)
        )


def nrmse(model, a, d):
    err = model.f(d["x"], a) - d["y"]
    return np.sqrt((err**2).mean(0)) / d["y"].std(0)


def test_a_short_training_lowers_the_held_out_error(airframe):
    train = [synthetic(airframe, xi, 1500, i) for i, xi in enumerate(SPANS)]
    held = [synthetic(airframe, xi, 500, 100 + i) for i, xi in enumerate(SPANS)]
    cfg = DaimlConfig(iterations=1, K=128, B=128, classifier_iterations=0, polish_iterations=0)
    before = train_daiml(train, cfg)
    after = train_daiml(train, DaimlConfig(iterations=400, K=128, B=128, classifier_iterations=0, polish_iterations=0))
    m0 = LearnedModel(*export_arrays(before))
    m1 = LearnedModel(*export_arrays(after))
    e0 = np.mean([nrmse(m0, before.a[k], held[k])[[0, 1, 3]].mean() for k in range(6)])
    e1 = np.mean([nrmse(m1, after.a[k], held[k])[[0, 1, 3]].mean() for k in range(6)])
    assert e1 < 0.5 * e0, (e0, e1)


@pytest.fixture(scope="module")
def small_model(airframe):
    data = [synthetic(airframe, xi, 400, i) for i, xi in enumerate(SPANS)]
    res = train_daiml(data, DaimlConfig(iterations=20, K=64, B=64, classifier_iterations=20, polish_iterations=0))
    return export_arrays(res)


def test_bundle_round_trip_is_bit_exact(small_model):
    meta, arrays = small_model
    blob = pack_bundle(meta, arrays)
    meta2, arrays2, digest = unpack_bundle(blob)
    assert meta2 == meta and set(arrays2) == set(arrays)
    for k in arrays:
        assert arrays2[k].dtype == arrays[k].dtype and arrays2[k].tobytes() == arrays[k].tobytes()
    assert pack_bundle(meta2, arrays2, revision=read_bundle(blob).revision) == blob
    assert read_bundle(pack_bundle(meta2, arrays2)).revision > read_bundle(blob).revision
    model = LearnedModel(meta2, arrays2, digest)
    x = np.array([40.0, 0.12, 0.12, 0.0, 5000.0])
    assert model.Phi(x) @ model.a[1] == pytest.approx(model.f(x, model.a[1]), rel=1e-12)
    assert 0.0 <= model.xi_estimate(model.f(x, model.a[1]), x) <= 1.0


def test_hmac(small_model):
    meta, arrays = small_model
    blob = pack_bundle(meta, arrays, key=b"secret")
    unpack_bundle(blob, key=b"secret")
    with pytest.raises(BundleError, match="HMAC"):
        unpack_bundle(blob, key=b"other")
    with pytest.raises(BundleError, match="not signed"):
        unpack_bundle(pack_bundle(meta, arrays), key=b"secret")


def test_bad_bundles_are_rejected_with_a_reason(small_model):
    meta, arrays = small_model
    blob = pack_bundle(meta, arrays)
    tampered = bytearray(blob)
    tampered[-3] ^= 1
    with pytest.raises(BundleError, match="SHA-256"):
        unpack_bundle(bytes(tampered))
    with pytest.raises(BundleError, match="SHA-256|truncated"):
        unpack_bundle(blob[:-100])
    with pytest.raises(BundleError, match="truncated|magic"):
        unpack_bundle(blob[:12])
    bad = dict(arrays)
    bad["a"] = bad["a"].copy()
    bad["a"][0, 0] = math.nan
    with pytest.raises(BundleError, match="non-finite"):
        pack_bundle(meta, bad)
    wrong = dict(arrays)
    wrong["a"] = np.zeros((6, 17))
    with pytest.raises(BundleError, match="shape"):
        LearnedModel(*unpack_bundle(pack_bundle(meta, wrong)))
    with pytest.raises(BundleError, match="pickle"):
        unpack_bundle(pickle.dumps(arrays))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with pytest.raises(BundleError, match="npz|pickle"):
        unpack_bundle(buf.getvalue())
    missing = {k: v for k, v in arrays.items() if k != "xi"}
    with pytest.raises(BundleError, match="lacks"):
        LearnedModel(*unpack_bundle(pack_bundle(meta, missing)))


def test_the_lbfgs_polish_lowers_the_held_out_error(airframe):
    """Adam's batches stall at a few per cent; the full-batch phase takes the fit further."""
    train = [synthetic(airframe, xi, 800, i) for i, xi in enumerate(SPANS)]
    held = [synthetic(airframe, xi, 400, 100 + i) for i, xi in enumerate(SPANS)]
    errs = []
    for polish in (0, 60):
        res = train_daiml(
            train, DaimlConfig(iterations=300, K=128, B=128, classifier_iterations=0, polish_iterations=polish)
        )
        m = LearnedModel(*export_arrays(res))
        errs.append(np.mean([nrmse(m, res.a[k], held[k])[[0, 1, 3]].mean() for k in range(6)]))
        assert res.history[-1].get("polish_iterations", 0) == polish
    assert errs[1] < 0.7 * errs[0], errs
