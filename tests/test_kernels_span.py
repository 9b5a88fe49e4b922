"""The span-state designs' compiled step (``morph_core.kernels.span_game``) against the numpy path.

``csdre_manifold``, ``csdre_paper`` and ``sdre_coop`` fly the span as a state of the design; with the
kernels on, the SDC model, the augmentation, the game (or the joint Riccati equation), its warm
iterations, the gains and the command are one compiled call each. Tolerances, and why:
- gains and commands on recorded states, step after step (the warm starts carry over): 1e-10 relative
  (the iterations amplify the model's rounding by the problem's conditioning; measured ~1e-13), with
  the same sources, iteration counts, statuses and counters; A_c's largest real eigenvalue part 1e-9
  (eigenvalues of a close pair move by more than the matrix's rounding; measured ~1e-10);
- whole flights: J within 1e-9 relative, the same iteration and fallback counts; each path repeats
  bit for bit.
"""

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pytest
from recorded_states import FAR, X0

from morph_core import kernels

pytestmark = pytest.mark.skipif(not kernels.numba_available(), reason="numba not installed")

ROWS = ["csdre_manifold", "csdre_paper", "sdre_coop"]


@pytest.fixture(scope="module")
def setup():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    return TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME))), LearnedModel.from_file(default_bundle_path())


def _controller(row, setup, compiled, **params):
    from autopilot.params import CONTROLLERS, ParamStore
    from autopilot.vehicle import build_controller
    from gcs_tools.bench.paper import TARGET

    trims, model = setup
    with tempfile.TemporaryDirectory() as tmp, kernels.forced(compiled):
        store = ParamStore(Path(tmp) / "p.json")
        store.set("CTRL_TYPE", CONTROLLERS.index(row))
        for name, value in params.items():
            store.set(name, value)
        ctl = build_controller(store, trims, model)
        ctl.set_target(TARGET)
    return ctl


def _pair(row, setup, **params):
    """(numpy, compiled) controllers; the compiled one must take the one-call step."""
    a, b = _controller(row, setup, False, **params), _controller(row, setup, True, **params)
    assert a._span_compiled is None and b._span_compiled is not None

    def numpy_path_taken(x_n):  # the compiled controller must never fall back to the Python game
        raise AssertionError("the compiled controller took the numpy game")

    b._solve_span_game = numpy_path_taken
    return a, b


@pytest.fixture(scope="module")
def flight_states(setup):
    """States of a real flight: csdre_manifold from x_n(0) with the paper's noise, numpy path, 4 s, every 10th."""
    from morph_core.airframe import load_airframe
    from morph_core.simlink import ActuatorCommand
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    ctl = _controller("csdre_manifold", setup, False)
    with kernels.forced(False):
        plant = Plant(load_airframe(data_path(DEFAULT_AIRFRAME)), load_settings(data_path("noise_paper.toml")))
    states = []
    for _ in range(400):
        x = plant.sensed_state()
        states.append(np.array(x, dtype=float))
        c = ctl.command(x)
        ctl.refresh()
        plant.set_demand(ActuatorCommand(min(0.7, max(-0.7, c.elevator_rad)), c.throttle_pct, c.xi))
        plant.step()
    return [X0, *states[::10], *FAR]


def _close(u, v, rtol=1e-10):
    u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
    assert u.shape == v.shape
    assert np.abs(u - v).max() <= rtol * max(np.abs(u).max(), 1e-300), (u, v)


def _same_books(a, b):
    sa, sb = a.stats(), b.stats()
    for s in (sa, sb):
        for key in ("solve_time_median_s", "solve_time_max_s"):
            s["solver"].pop(key, None)
    assert sa == sb


@pytest.mark.parametrize("row", ROWS)
def test_gains_and_commands_to_rounding_on_recorded_states(setup, flight_states, row):
    a, b = _pair(row, setup)
    for i, x in enumerate(flight_states):
        if i >= len(flight_states) - len(FAR):  # the far states from a cold start: that branch is compared too
            for ctl in (a, b):
                ctl.solver.last = ctl.solver.seed = None
        ga, gb = a.gains(x), b.gains(x)
        assert ga[2] == gb[2] == "nash"
        assert ga[0].shape == gb[0].shape == (2, 6)
        _close(ga[0], gb[0])
        _close(ga[1], gb[1])
        sa, sb = a.solver.last, b.solver.last
        assert (sa.iterations, sa.status, sa.cold_start) == (sb.iterations, sb.status, sb.cold_start)
        # the spectral abscissa is as sensitive as the eigenvalues (a close pair): 1e-9, the verdict the same
        _close(sa.max_real_eig, sb.max_real_eig, 1e-9)
        ca, cb = a.command(x), b.command(x)  # pipelined: the gains just solved, the span state moved
        _close(list(vars(ca).values()), list(vars(cb).values()))
        a.refresh(), b.refresh()
    _same_books(a, b)
    assert a.stats()["solver"]["cold_starts"] == 1 + len(FAR)


@pytest.mark.parametrize("row", ROWS)
def test_budgets_deadlines_and_failures_keep_the_same_books(setup, flight_states, row):
    # one iteration a solve: every warm solve stops at max_iter and falls back to the last good gains
    a, b = _pair(row, setup, NASH_MAX_ITER=1)
    for x in flight_states[:12]:
        ga, gb = a.gains(x), b.gains(x)
        assert ga[2] == gb[2]
        _close(ga[0], gb[0])
    _same_books(a, b)
    assert a.stats()["solver"]["not_converged"] > 0
    # real time with a budget no solve reaches: the deadline is checked between iterates and never fires
    a, b = _pair(row, setup, NASH_BUDGET=0.05)
    for ctl in (a, b):
        ctl.set_lockstep(False)
    for x in flight_states[:12]:
        ga, gb = a.gains(x), b.gains(x)
        _close(ga[0], gb[0])
        assert a.solver.last.iterations == b.solver.last.iterations
    _same_books(a, b)
    # states the model refuses, then a good one: the same errors caught, fallbacks counted alike
    for x in (np.array([-3.0, 0.1, 0.1, 0.0, 5000.0]), np.array([35.0, np.nan, 0.1, 0.0, 5000.0]), X0):
        ga, gb = a.gains(x), b.gains(x)
        assert ga[2] == gb[2]
        _close(ga[0], gb[0])
    assert a.last_error == b.last_error != ""
    assert a.fallbacks == b.fallbacks
    _same_books(a, b)


@pytest.mark.parametrize("row", ROWS)
def test_a_cold_start_that_fails_is_caught_and_counted_alike(setup, flight_states, row, monkeypatch):
    from autopilot.controllers import compiled_game, nash, sdre_coop
    from autopilot.controllers.nash import NashSolveError

    def no_care(*args):
        raise NashSolveError("the auxiliary CARE has no stabilizing solution (forced)")

    for module, name in ((nash, "auxiliary_start"), (compiled_game, "auxiliary_start"), (sdre_coop, "_cold_start")):
        monkeypatch.setattr(module, name, no_care)
    a, b = _pair(row, setup)
    for x in flight_states[:3]:
        ga, gb = a.gains(x), b.gains(x)
        assert ga[2] == gb[2] == "lqr"
        _close(ga[0], gb[0])
    assert a.solver.counters["exceptions"] == 3
    assert a.solver.last_error == b.solver.last_error
    _same_books(a, b)


@pytest.mark.parametrize("row", ROWS)
def test_whole_flight_same_cost_and_counts_and_each_path_repeats(row):
    from gcs_tools.scenarios import load_scenario
    from gcs_tools.scenarios.flight import fly

    sc = load_scenario("paper")
    sc = dataclasses.replace(sc, duration_s=20.0)
    runs = {}
    for compiled in (False, True, True):
        with kernels.forced(compiled):
            runs.setdefault(compiled, []).append(fly(sc, row, 1, trajectory=True))
    (n,), (c1, c2) = runs[False], runs[True]
    assert not n.metrics.get("failed") and not c1.metrics.get("failed")
    for key in c1.trajectory:
        assert np.array_equal(c1.trajectory[key], c2.trajectory[key], equal_nan=True), key  # bit for bit
    assert abs(c1.metrics["J"] - n.metrics["J"]) <= 1e-9 * abs(n.metrics["J"])
    for s in (n.stats, c1.stats):
        for key in ("solve_time_median_s", "solve_time_max_s"):
            s["solver"].pop(key, None)
    assert n.stats == c1.stats


def test_the_first_sweeps_hurwitz_test_agrees_with_the_eigenvalues():
    # Lyapunov's theorem with Q > 0: the first sweep's solution is positive definite exactly when A_c is Hurwitz;
    # on random games and starts (stabilizing or not) the verdict, and then every iterate, are the eigenvalues'
    from morph_core.kernels import nash as kn

    rng = np.random.default_rng(7)
    verdicts = set()
    for trial in range(200):
        n = 6
        b = kn.Buffers(n)
        A = rng.normal(size=(n, n)) + rng.uniform(-2.0, 1.0) * np.eye(n)
        for l in range(2):
            B = rng.normal(size=(n, 1 + l))
            b.S[l] = B @ B.T
            C = rng.normal(size=(n, n))
            b.Q[l] = C @ C.T + 0.1 * np.eye(n)
            C = rng.normal(size=(n, n))
            b.P[l] = rng.uniform(0.0, 3.0) * (C @ C.T)
        b.A[...] = A
        start = b.P.copy()
        out = []
        for lyap in (0, 1):
            b.P[...] = start
            b.ist[:] = 0
            b.fst[:] = 0.0
            b.ist[kn.IST_MAX_ITER] = b.ist[kn.IST_LIMIT] = 5
            b.ist[kn.IST_WAIT], b.ist[kn.IST_HAS_START], b.ist[kn.IST_LYAP_CHECK] = 4, 1, lyap
            b.fst[kn.FST_EPS], b.fst[kn.FST_SWITCH], b.fst[kn.FST_NEWTON_THRESHOLD] = 1e-9, 1e-2, 1e-4
            b.run()
            out.append((int(b.ist[kn.IST_STATUS]), int(b.ist[kn.IST_ITERATIONS]), b.P.copy()))
        (s0, i0, p0), (s1, i1, p1) = out
        assert s0 == s1, trial
        if s0 != kn.NEED_COLD:
            assert i0 == i1 and np.array_equal(p0, p1, equal_nan=True), trial
        verdicts.add(s0 == kn.NEED_COLD)
    assert verdicts == {True, False}  # both kinds of start were met
