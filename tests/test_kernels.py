"""The compiled kernels against the numpy path, on states of a real flight and far from trim.

Tolerances, and why:
- the plant's physics step: bit for bit (the same operations in the same order, the same C
  library functions, no fused multiply-add), with and without noise, so a seed gives the same
  truth log whenever the commands are the same;
- the SDC factorization: 1e-12 of the size of each matrix (BLAS sums and the vectorized tanh,
  at most 2 ulp from the C library's, round differently; measured ~3e-15);
- the Nash pair: 1e-10 relative (the iterations amplify the model's rounding by the problem's
  conditioning; measured ~1e-14), with the same iteration counts and status;
- commands: 1e-12 relative (a few multiply-adds in another order);
- whole flights, compiled against numpy: within 1e-8 of each state's scale after 20 s (rounding
  differences of 1e-13 in the commands stay that small in the stable closed loop; measured
  ~1e-13).
"""

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from recorded_states import FAR, X0

from morph_core import kernels

pytestmark = pytest.mark.skipif(not kernels.numba_available(), reason="numba not installed")


@pytest.fixture(scope="module")
def setup():
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.trim_cache import TrimCache
    from morph_core.airframe import load_airframe

    design = load_airframe(data_path(DEFAULT_AIRFRAME))
    return TrimCache(design), LearnedModel.from_file(default_bundle_path())


def _controller(row, trims, model, compiled):
    from autopilot.params import CONTROLLERS, ParamStore
    from autopilot.vehicle import build_controller
    from gcs_tools.bench.paper import TARGET

    with tempfile.TemporaryDirectory() as tmp, kernels.forced(compiled):
        params = ParamStore(Path(tmp) / "p.json")
        params.set("CTRL_TYPE", CONTROLLERS.index(row))
        ctl = build_controller(params, trims, model)
        ctl.set_target(TARGET)
    return ctl


def _plant(compiled, noise=False, seed=0):
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    with kernels.forced(compiled):
        return Plant(
            load_airframe(data_path(DEFAULT_AIRFRAME)),
            load_settings(data_path("noise_paper.toml") if noise else None).with_changes(seed=seed),
        )


def _fly(ctl, plant, steps):
    from morph_core.simlink import ActuatorCommand

    rows = []
    for _ in range(steps):
        c = ctl.command(plant.state)
        refresh = getattr(ctl, "refresh", None)
        if refresh is not None:
            refresh()
        plant.set_demand(
            ActuatorCommand(
                min(0.7, max(-0.7, c.elevator_rad)),
                min(100.0, max(0.0, c.throttle_pct)),
                min(1.0, max(0.0, c.xi)),
            )
        )
        plant.step()
        rows.append((*plant.state, plant.track_m, *vars(plant.applied).values()))
    return np.array(rows)


@pytest.fixture(scope="module")
def flight_states(setup):
    """States of a real flight: csdre_manifold from x_n(0), numpy path, 3 s, every 10th step."""
    trims, model = setup
    rows = _fly(_controller("csdre_manifold", trims, model, False), _plant(False), 300)
    return [X0, *rows[::10, :5], *FAR]


def test_the_switch_builds_the_numpy_path(monkeypatch, setup):
    trims, model = setup
    monkeypatch.setenv(kernels.ENV_VAR, "0")
    assert not kernels.enabled()
    assert _plant(kernels.enabled())._compiled is None
    from autopilot.controllers.nash import OnlineNash, solve_nash

    assert OnlineNash().solver is solve_nash
    monkeypatch.setenv(kernels.ENV_VAR, "1")
    assert kernels.enabled() and _plant(True)._compiled is not None


@pytest.mark.parametrize("noise", [False, True])
def test_plant_step_is_bit_for_bit(noise):
    from morph_core.simlink import ActuatorCommand

    rng = np.random.default_rng(1)
    commands = [
        ActuatorCommand(
            -0.29 + 0.2 * rng.standard_normal(), 42 + 30 * rng.standard_normal(), 0.2 + 0.5 * rng.standard_normal()
        )
        for _ in range(2000)
    ]
    runs, samples = [], []
    for compiled in (False, True):
        plant = _plant(compiled, noise, seed=7)
        rows, sims = [], [plant.sample()]  # the first before any step: actuators not yet moved
        for cmd in commands:
            plant.set_demand(cmd)
            plant.step()
            rows.append(
                (
                    *plant.state,
                    plant.track_m,
                    *vars(plant.applied).values(),
                    *vars(plant.actuators).values(),
                    *plant.sample().state,
                )
            )
            sims.append(plant.sample())
        runs.append(np.array(rows))
        samples.append(sims)
    assert np.array_equal(runs[0], runs[1])
    # the whole sensor view (position, velocity, specific force, indicated airspeed) bit for bit
    assert all(vars(a) == vars(b) for a, b in zip(*samples)) and samples[0] == samples[1]


@pytest.mark.parametrize("wind", ["moderate", "shear", "headwind_gust"])
def test_the_wind_step_to_rounding_and_each_path_repeats_exactly(wind):
    """In a wind the whole step is compiled (actuators, integration, the wind model): the same to
    rounding (numba's hypot in the RK4 stages may differ from CPython's in the last bit), each path
    repeats bit for bit."""
    from morph_core.airframe import load_airframe
    from morph_core.simlink import ActuatorCommand
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings
    from sitl_plant.wind import load_wind

    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    rng = np.random.default_rng(2)
    commands = [
        ActuatorCommand(
            -0.29 + 0.02 * rng.standard_normal(), 42 + 5 * rng.standard_normal(), 0.2 + 0.1 * rng.standard_normal()
        )
        for _ in range(1500)
    ]
    runs = []
    for compiled in (False, True, True):
        with kernels.forced(compiled):
            plant = Plant(af, load_settings(data_path("noise_paper.toml")).with_changes(seed=5), wind=load_wind(wind))
        assert (plant._compiled is not None) == compiled and (plant.wind_model.compiled is not None) == compiled
        rows = []
        for cmd in commands:
            plant.set_demand(cmd)
            plant.step()
            w = plant.wind_sample
            rows.append((*plant.state, *plant.inertial_state, plant.track_m, w.x_m_s, w.z_m_s, *plant.sample().state))
        runs.append(np.array(rows))
    assert np.array_equal(runs[1], runs[2])
    scale = np.abs(runs[0]).max(axis=0) + 1e-300
    assert (np.abs(runs[0] - runs[1]).max(axis=0) <= 1e-9 * scale).all()


def test_the_sensor_kernel_uses_the_products_constants():
    from morph_core import geo, simlink
    from morph_core.kernels import physics

    assert physics.RHO_SEA_LEVEL == simlink._RHO_SEA_LEVEL and physics.EARTH_RADIUS_M == geo.EARTH_RADIUS_M


def test_plant_divergence_is_reported_alike():
    from morph_core.simlink import ActuatorCommand
    from sitl_plant.plant import PlantDiverged

    messages = []
    for compiled in (False, True):
        plant = _plant(compiled)
        plant.state = (40.0, 0.1, -0.4, 0.0, 30.0)  # set from outside: the kernel must take it
        plant.set_demand(ActuatorCommand(0.7, 0.0, 0.0))  # nose down, no throttle, 30 m up: it crashes
        with pytest.raises(PlantDiverged) as exc:
            for _ in range(2000):
                plant.step()
        messages.append((str(exc.value), plant.steps, plant.state))
    assert messages[0] == messages[1]


@pytest.mark.parametrize("mode, rank", [("manifold", 1), ("paper", None)])
def test_sdc_factorization_to_rounding(setup, flight_states, mode, rank):
    from autopilot.controllers.sdc import SdcModel

    trims, model = setup
    lin = trims.get(40.0, 5000.0, 0.2)
    models = []
    for compiled in (False, True):
        with kernels.forced(compiled):
            m = SdcModel(model, trims.airframe, mode=mode, rank=rank)
        m.set_trim_point(lin.trim)
        models.append(m)
    assert models[0].kernel is None and models[1].kernel is not None
    u_e = np.array(lin.trim.inputs)
    for x in flight_states:
        a, b = models[0].at(x), models[1].at(x)
        for name in ("A", "Bu", "Ba", "F", "x"):
            u, v = getattr(a, name), getattr(b, name)
            # F sums terms of the size of g(x) u_e that cancel at the trim: rounding is relative to them
            scale = max(np.abs(u).max(), np.abs(a.Bu @ u_e).max() if name == "F" else 0.0, 1e-300)
            assert np.abs(u - v).max() <= 1e-12 * scale, (name, x)
        np.testing.assert_allclose(b.A @ b.x, b.F, rtol=0, atol=1e-12 * np.abs(b.A).max() * np.abs(b.x).max() + 1e-15)


def test_tanh_within_two_ulp_of_the_c_library():
    from morph_core.kernels.fastmath import tanh_inplace

    rng = np.random.default_rng(2)
    v = np.concatenate(
        [
            rng.normal(0, 3, 200_000),
            rng.uniform(-0.7, 0.7, 100_000),
            rng.uniform(-45, 45, 50_000),
            [0.0, -0.0, 0.625, -0.625, np.nextafter(0.625, 0), 5e-324, 1e-300, 19.1, 40.0, 1e300],
        ]
    )
    out = v.copy()
    tanh_inplace(out, np.empty(v.size, dtype=np.int64))
    ref = np.array([math.tanh(t) for t in v])
    ulp = np.abs(out - ref) / np.spacing(np.maximum(np.abs(ref), 5e-324))
    assert ulp.max() <= 2.0
    assert np.signbit(out[v == 0]).tolist() == np.signbit(v[v == 0]).tolist()
    special = np.array([np.nan, np.inf, -np.inf])
    tanh_inplace(special, np.empty(3, dtype=np.int64))
    assert math.isnan(special[0]) and special[1:].tolist() == [1.0, -1.0]


def test_eigenvalues_match_lapack():
    from morph_core.kernels.nash import max_real_eig

    rng = np.random.default_rng(3)
    work, wr, wi = np.zeros((6, 5)), np.zeros(5), np.zeros(5)
    for k in range(3000):
        A = rng.standard_normal((5, 5)) * (np.logspace(-3, 3, 5)[None, :] if k % 3 == 0 else 1.0)
        ref = np.linalg.eigvals(A)
        assert abs(max_real_eig(A, work, wr, wi) - ref.real.max()) <= 1e-11 * np.abs(ref).max()
    assert math.isnan(max_real_eig(np.full((5, 5), np.nan), work, wr, wi))


def test_nash_pair_to_rounding(setup, flight_states):
    from autopilot.controllers.csdre import GAME_Q, GAME_R
    from autopilot.controllers.nash import GameProblem, solve_nash, solve_nash_compiled
    from autopilot.controllers.sdc import SdcModel

    trims, model = setup
    lin = trims.get(40.0, 5000.0, 0.2)
    Q, R = np.diag(GAME_Q), np.diag(GAME_R)
    for mode, rank in (("manifold", 1), ("paper", None)):
        with kernels.forced(False):
            sdc = SdcModel(model, trims.airframe, mode=mode, rank=rank)
        sdc.set_trim_point(lin.trim)
        Ra = np.full(sdc.m_a, 100.0) if mode == "paper" else 100.0 * sdc.manifold.line_coef[:-1] ** 2
        for x in flight_states:
            pt = sdc.at(x)
            problem = GameProblem(pt.A, pt.Bu, pt.Ba, Q, Q, R, Ra)
            for newton in (True, False):
                a = solve_nash(problem, eps=1e-10, newton=newton)
                b = solve_nash_compiled(problem, eps=1e-10, newton=newton)
                warm = (a.Pu * 1.01, a.Pa * 0.99)
                c = solve_nash(problem, warm, eps=1e-10, newton=newton, max_iter=3)
                d = solve_nash_compiled(problem, warm, eps=1e-10, newton=newton, max_iter=3)
                for s, t in ((a, b), (c, d)):
                    assert (s.status, s.iterations, s.newton_steps, s.cold_start) == (
                        t.status,
                        t.iterations,
                        t.newton_steps,
                        t.cold_start,
                    )
                    for name in ("Pu", "Pa", "Ku", "Ka"):
                        u, v = getattr(s, name), getattr(t, name)
                        assert np.abs(u - v).max() <= 1e-10 * np.abs(u).max(), (mode, name)
                    assert abs(s.max_real_eig - t.max_real_eig) <= 1e-10 * abs(s.max_real_eig)
                    if s.converged:  # residuals are themselves at rounding level: both small, not equal
                        assert max(t.residual_u, t.residual_a) <= max(10 * s.residual_u, 10 * s.residual_a, 1e-12)


def test_joint_riccati_to_rounding(setup, flight_states):
    """sdre_coop's Kleinman iterations: compiled against numpy on recorded states, cold, warm (one that
    stabilizes and one that does not), under an iteration budget and with a deadline."""
    import time

    from autopilot.controllers.sdre_coop import solve_joint, solve_joint_compiled

    trims, model = setup
    ctl = _controller("sdre_coop", trims, model, False)
    assert (
        ctl.solver.solver is solve_joint
        and _controller("sdre_coop", trims, model, True).solver.solver is solve_joint_compiled
    )
    for x in flight_states:
        pt = ctl.sdc.at(x)
        problem = (ctl._template or _joint_problem(ctl, pt)).with_dynamics(pt.A, pt.Bu, pt.Ba)
        a = solve_joint(problem, None, eps=1e-10)
        cases = [
            (None, {}),
            ((a.Pu * 1.01, None), {}),
            ((a.Pu * 1.01, None), {"max_iter": 1}),
            ((-100.0 * np.eye(5), None), {}),
            ((np.full((5, 5), np.nan), None), {}),
            ((a.Pu * 1.01, None), {"deadline": time.perf_counter() + 60.0}),
        ]
        for start, options in cases:
            s, t = (
                solve_joint(problem, start, eps=1e-10, **options),
                solve_joint_compiled(problem, start, eps=1e-10, **options),
            )
            assert (s.status, s.iterations, s.cold_start, s.converged) == (
                t.status,
                t.iterations,
                t.cold_start,
                t.converged,
            )
            for name in ("Pu", "Ku", "Ka"):
                u, v = getattr(s, name), getattr(t, name)
                assert np.abs(u - v).max() <= 1e-10 * np.abs(u).max(), name
            assert abs(s.max_real_eig - t.max_real_eig) <= 1e-10 * abs(s.max_real_eig)
            assert t.residual_u <= max(10 * s.residual_u, 1e-12)


def _joint_problem(ctl, pt):
    from autopilot.controllers.nash import GameProblem

    return GameProblem(pt.A, pt.Bu, pt.Ba, ctl.Q, ctl.Q, ctl.R, ctl.Ra)


@pytest.mark.parametrize(
    "row", ["lqr_fixed_span", "lqr_span_input", "lqr_learned", "adp", "csdre_manifold", "sdre_coop"]
)
def test_commands_to_rounding(setup, flight_states, row):
    trims, model = setup
    a, b = (_controller(row, trims, model, compiled) for compiled in (False, True))
    for x in flight_states:
        for ctl in (a, b):
            getattr(ctl, "refresh", lambda: None)()
        u, v = np.array(list(vars(a.command(x)).values())), np.array(list(vars(b.command(x)).values()))
        np.testing.assert_allclose(v, u, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("row", ["lqr_fixed_span", "csdre_manifold", "sdre_coop"])
def test_whole_flight_to_rounding_and_each_path_repeats_exactly(setup, row):
    trims, model = setup
    runs = {}
    for compiled in (False, True, True):
        runs.setdefault(compiled, []).append(
            _fly(_controller(row, trims, model, compiled), _plant(compiled, True, 3), 2000)
        )
    assert np.array_equal(runs[True][0], runs[True][1])  # same seed, same truth log, bit for bit
    a, b = runs[False][0], runs[True][0]
    scale = np.abs(a).max(axis=0) + 1e-300
    assert (np.abs(a - b).max(axis=0) <= 1e-8 * scale).all()
