"""The ADP learner's compiled Bellman errors and update laws against the numpy path.

Tolerances, and why: the monomials and their gradients are the same products (bit for bit);
the sums run in another order and the critic's solve is LAPACK's on both paths, so a batch and
one update agree to 1e-10 relative of each array's size on recorded batches of a real
pre-convergence (measured ~1e-14). Whole flights: J within 1e-9 relative and the same iteration,
rejection and fallback counts (the iterations are counted, never timed, so they must match).
"""

import dataclasses

import numpy as np
import pytest

from morph_core import kernels

pytestmark = pytest.mark.skipif(not kernels.numba_available(), reason="numba not installed")


def _close(a, b, rtol=1e-10):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= rtol * (np.abs(a).max() + 1e-300)


@pytest.fixture(scope="module")
def recorded():
    """Batches (E, F, G) and learner weights from a numpy-path ADP pre-convergence at the paper's target."""
    import tempfile
    from pathlib import Path

    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.params import CONTROLLERS, ParamStore
    from autopilot.trim_cache import TrimCache
    from autopilot.vehicle import build_controller
    from gcs_tools.bench.paper import TARGET
    from morph_core.airframe import load_airframe

    trims = TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))
    model = LearnedModel.from_file(default_bundle_path())
    cases = []
    with tempfile.TemporaryDirectory() as tmp, kernels.forced(False):
        params = ParamStore(Path(tmp) / "p.json")
        params.set("CTRL_TYPE", CONTROLLERS.index("adp"))
        ctl = build_controller(params, trims, model)
        ctl.set_target(TARGET)  # pre-converged: weights with cubic terms, a used information matrix
        ac = ctl.learner
        rng = np.random.default_rng(7)
        for M, radius in ((25, 0.3), (201, 1.0), (1, 0.0)):
            E = rng.standard_normal((M, 5)) * radius * np.array([5.0, 0.1, 0.1, 0.1, 10.0])
            F, G = ctl.dyn.evaluate(E)
            cases.append((E, F, G))
    return ac, cases


def _learners(ac):
    from autopilot.controllers.adp_learning import ActorCritic

    out = []
    for compiled in (False, True):
        with kernels.forced(compiled):
            b = ActorCritic(ac.basis, ac.Q, ac.R, ac.gains, ac.Wc, ac.Wa)
        b.info = ac.info.copy()
        out.append(b)
    assert out[0]._tables is None and out[1]._tables is not None
    return out


@pytest.mark.parametrize("discount", [0.0, 0.7])
def test_bellman_batch_to_rounding(recorded, discount):
    ac, cases = recorded
    a, b = _learners(ac)
    for E, F, G in cases:
        u, v = a.bellman(E, F, G, discount), b.bellman(E, F, G, discount)
        assert np.array_equal(u.grads, v.grads)  # the same products
        for name in ("delta", "omega", "grad_va", "mu", "edot"):
            _close(getattr(u, name), getattr(v, name))


@pytest.mark.parametrize("current, active, beta, ka1", [(True, None, None, None), (False, 15, 0.3, 0.6)])
def test_update_to_rounding(recorded, current, active, beta, ka1):
    ac, cases = recorded
    a, b = _learners(ac)
    for E, F, G in cases:
        batch = a.bellman(E, F, G)
        for ctl in (a, b):
            ctl.update(batch, current=current, active=active, beta=beta, ka1=ka1)
        _close(a.Wc, b.Wc)
        _close(a.Wa, b.Wa)
        _close(a.info, b.info)
        if active is not None:  # the inactive weights keep their values on both paths
            assert np.array_equal(a.Wc[active:], b.Wc[active:]) and np.array_equal(a.Wa[active:], b.Wa[active:])
        assert a.iterations == b.iterations


@pytest.mark.parametrize(
    "row, scenario", [("adp", "paper"), ("adp_zero_init", "paper"), ("adp_airframe", "turbulence-moderate")]
)
def test_whole_flight_same_cost_and_counts(row, scenario):
    from gcs_tools.scenarios import fly, load_scenario

    s = dataclasses.replace(load_scenario(scenario), duration_s=10.0)
    runs = {}
    for compiled in (False, True, True):
        with kernels.forced(compiled):
            runs.setdefault(compiled, []).append(fly(s, row, 0))
    a, b = runs[False][0], runs[True][0]
    assert runs[True][0].metrics == runs[True][1].metrics  # each path repeats exactly
    assert abs(a.metrics["J"] - b.metrics["J"]) <= 1e-9 * abs(a.metrics["J"])
    assert a.metrics["failed"] == b.metrics["failed"]
    for key in ("iterations_total", "pre_iterations_done", "rejected_updates", "skipped_updates", "fallback_kinds"):
        assert a.stats[key] == b.stats[key], key
    assert a.stats["iterations_total"] >= 400  # the pre-convergence and the online steps were flown


@pytest.mark.parametrize("kind", ["airframe", "learned"])
def test_model_batch_to_rounding(recorded, kind):
    """g(x) and the drift with its span column on the batch: the kernels against longitudinal's numpy."""
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.controllers.adp_model import ErrorDynamics, make_model
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from gcs_tools.bench.paper import TARGET
    from morph_core.airframe import load_airframe
    from morph_core.trim import trim_level

    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    learned = LearnedModel.from_file(default_bundle_path()) if kind == "learned" else None
    trim = trim_level(af, TARGET.airspeed_m_s, TARGET.alt_m, 0.5)
    dyns = []
    for compiled in (False, True):
        with kernels.forced(compiled):
            dyns.append(ErrorDynamics.at_trim(make_model(kind, af, learned), trim))
    assert (dyns[0].model._c is None) and (dyns[1].model._c is not None)
    _close(dyns[0].A, dyns[1].A)
    for E, _, _ in recorded[1]:
        for u, v in zip(dyns[0].evaluate(E), dyns[1].evaluate(E)):
            _close(u, v, 1e-12)


@pytest.mark.parametrize(
    "argv",
    [[], ["t"], ["t", "nan", "adp", "paper"], ["t", "-1", "adp", "paper"], ["t", "1e12", "adp", "paper"],
     ["t", "5", "adp", "paper", "0"], ["t", "5", "adp", "paper", "x"], ["t", "5", "nosuchrow", "paper"],
     ["t", "5", "adp", "nosuchscenario"]],
)  # fmt: skip
def test_adp_cost_bad_arguments_exit_2(argv, capsys):
    from gcs_tools.bench.adp_cost import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("adp_cost: ")
