"""The per-step loop's two paths: the compiled kernels (actuator monitor, the plant's step in a wind with
the Dryden filters and gusts) give the numbers of the Python path (``MORPH_COMPILED=0``), and each path
gives the same flight from the same seed every time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import actuators
from autopilot.actuators import ActuatorMonitor
from autopilot.params import ParamStore
from morph_core import kernels
from morph_core.simlink import ActuatorCommand
from sitl_plant.wind import Gust, WindModel, WindSettings

pytestmark = pytest.mark.skipif(not kernels.numba_available(), reason="the compiled path needs numba")


def _monitor_run(compiled: bool, seed: int, dt_s: float = 0.01):
    """A monitor driven through everything it judges: a healthy rate-limited span, a jam, a release (the
    probe), a slow span, noise, NaN and inf readings, a gap and a restart of the clock, a pin, ACT_STATE
    cleared; what it said, held and wrote, and its span filter after every step."""
    rng = np.random.default_rng(seed)
    params = ParamStore(None)
    said, holds, trace = [], [], []
    with kernels.forced(compiled):
        mon = ActuatorMonitor(params, lambda sev, text: said.append((sev, text)), holds.append)
    assert isinstance(mon.channels, actuators._CompiledChannels if compiled else actuators._PythonChannels)
    pos, t = 0.2, 0.0
    for k in range(int(120.0 / dt_s)):
        phase = t // 15.0
        cmd = 0.9 if (t // 4.0) % 2 == 0 else 0.1
        if mon.stuck is not None:  # the designs fly the span where it is held
            cmd = mon.stuck
        if mon.probe is not None:
            cmd = mon.probe
        if phase in (1.0, 2.0):  # jammed
            pass
        elif phase == 4.0:  # slow
            pos += max(-0.05 * dt_s, min(0.05 * dt_s, cmd - pos))
        else:
            pos += max(-0.25 * dt_s, min(0.25 * dt_s, cmd - pos))
        meas_span = pos + 0.02 * rng.standard_normal()
        elev, thr = -0.05 + 0.01 * rng.standard_normal(), 50.0 + 20.0 * ((t // 3.0) % 2)
        meas_elev = elev if phase != 5.0 else 0.1  # an elevator that does not follow
        if k % 97 == 0:
            meas_span = math.nan
        if k % 131 == 0:
            elev = math.inf
        t_obs = t
        if k == 7000:
            t_obs = t + 5.0  # a gap: the models start again
        mon.observe(t_obs, ActuatorCommand(elev, thr, cmd), ActuatorCommand(meas_elev, thr, meas_span))
        if k == 8000:
            mon.span_pinned(0.4)
        if k == 9000:
            params.set("ACT_STATE", 0.0)  # the user clears the findings
        if k == 10000:
            params.set("SPAN_RATE_MAX", 0.2)
        trace.append((mon.state, mon.stuck, mon.probe, mon.channels.span_filtered, mon.channels.span_rate))
        t += dt_s
    acts = {n: params.get(n) for n in ("ACT_STATE", "ACT_SPAN_HELD", "ACT_SPAN_RATE")}
    return said, holds, trace, acts, mon.findings


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_actuator_monitor_is_the_python_one(seed):
    py, comp = _monitor_run(False, seed), _monitor_run(True, seed)
    said = [text for _, text in py[0]]
    # the run exercises the findings (else the comparison proves little)
    assert any("stuck" in s for s in said) and any("follows again" in s for s in said)
    assert any("slow" in s for s in said) and any("Elevator not following" in s for s in said)
    for a, b in zip(py, comp):
        assert a == b
    assert _monitor_run(True, seed) == comp  # and the compiled path repeats itself


def test_the_window_grows_for_shorter_steps():
    """At 1 ms steps a window holds ~500 samples: the compiled ring grows and still agrees."""
    py, comp = _monitor_run(False, 3, dt_s=0.001), _monitor_run(True, 3, dt_s=0.001)
    assert py == comp


def _wind(turbulence="moderate"):
    return WindSettings(
        name="mixed",
        along_track_m_s=-3.0,
        vertical_m_s=0.5,
        shear_per_s=0.01,
        shear_ref_alt_m=5000.0,
        turbulence=turbulence,
        gusts=(
            Gust("x", -4.0, 2.0, length_m=150.0),
            Gust("z", 2.5, 5.0, duration_s=1.5),
        ),
    )


@pytest.mark.parametrize("turbulence", ["light", "moderate", "severe", None])
def test_the_compiled_wind_model_is_the_python_one(turbulence):
    """sample and advance on either path: the same winds and statistics, bit for bit, through the
    low, blended and high altitude bands of the Dryden model and more than one block of draws."""
    runs = []
    for compiled in (False, True):
        with kernels.forced(compiled):
            m = WindModel(_wind(turbulence), seed=11)
        assert (m.compiled is not None) == compiled
        out = []
        for k in range(1200):
            alt = 6000.0 - 5.0 * k  # from above 2000 ft down into the low-altitude model
            w = m.sample(k * 10_000, alt, 0.05 * math.sin(0.01 * k))
            out.append((w.x_m_s, w.z_m_s, w.gust_u_m_s, w.gust_w_m_s))
            m.advance(40.0 + 5.0 * math.sin(0.003 * k), alt, 0.01)
        runs.append((out, m.stats()))
    assert runs[0] == runs[1]


def _plant(compiled: bool, wind, seed=5):
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    with kernels.forced(compiled):
        return Plant(af, load_settings(data_path("noise_paper.toml")).with_changes(seed=seed), wind=wind)


def test_the_plants_compiled_step_in_a_wind_is_the_python_one():
    """The whole step in a wind (actuators, RK4, wind moved on, air-relative state, the sensors): to
    rounding (numba's hypot inside the RK4 stages), and bit for bit on each path run again."""
    rng = np.random.default_rng(4)
    commands = [
        ActuatorCommand(
            -0.29 + 0.02 * rng.standard_normal(), 42 + 5 * rng.standard_normal(), 0.2 + 0.1 * rng.standard_normal()
        )
        for _ in range(1200)
    ]
    runs, stats = [], []
    for compiled in (False, True, True):
        plant = _plant(compiled, _wind())
        assert (plant._compiled is not None) == compiled
        rows = []
        for cmd in commands:
            plant.set_demand(cmd)
            plant.step()
            w, s = plant.wind_sample, plant.sample()
            rows.append(
                (*plant.state, *plant.inertial_state, plant.track_m, w.x_m_s, w.z_m_s, w.gust_u_m_s, w.gust_w_m_s)
                + (*s.state, s.lat_deg, *s.vel_ned_m_s, *s.accel_body_m_s2, s.ind_airspeed_m_s)
            )
        runs.append(np.array(rows))
        stats.append(plant.wind_stats())
    assert np.array_equal(runs[1], runs[2]) and stats[1] == stats[2]
    scale = np.abs(runs[0]).max(axis=0) + 1e-300
    assert (np.abs(runs[0] - runs[1]).max(axis=0) <= 1e-9 * scale).all()
    assert stats[0]["dryden"]["steps"] == stats[1]["dryden"]["steps"] == len(commands)


def test_a_diverging_plant_in_a_wind_is_reported_alike():
    from sitl_plant.plant import PlantDiverged

    messages = []
    for compiled in (False, True):
        plant = _plant(compiled, _wind())
        plant.state = plant._inertial = (40.0, 0.1, -0.6, 0.0, 5.0)  # set from outside: the kernel takes it
        plant.set_demand(ActuatorCommand(-0.3, 0.0, 0.2))
        with pytest.raises(PlantDiverged) as exc:
            for _ in range(2000):
                plant.step()
        messages.append(str(exc.value).split(" (")[0])
    assert messages[0] == messages[1] and "hit the ground" in messages[0]


def _fly(name: str, row: str = "lqr_learned", seed: int = 1):
    from gcs_tools.scenarios import load_scenario
    from gcs_tools.scenarios.flight import fly

    r = fly(load_scenario(name), row, seed, trajectory=True)
    return r, np.column_stack([r.trajectory[c] for c in r.trajectory])


@pytest.mark.parametrize("name", ["span-jam-0.2", "slow-span-0.05"])
def test_a_flight_with_either_actuator_monitor_has_the_same_truth_log(name, monkeypatch):
    """The monitor fires in these flights (a jam, a slow span): the truth log is the same to the last
    bit with the Python monitor, and again with the compiled one."""
    a, log_a = _fly(name)
    b, log_b = _fly(name)
    monkeypatch.setattr(actuators, "_channels", actuators._PythonChannels)
    c, log_c = _fly(name)
    assert log_a.tobytes() == log_b.tobytes() == log_c.tobytes()
    assert a.metrics == b.metrics == c.metrics
    assert "Span" in (a.metrics.get("failure_reason") or "") or a.stats is not None


@pytest.mark.parametrize("name", ["turbulence-moderate", "gust-1cos"])
def test_a_flight_in_a_wind_repeats_on_each_path(name):
    """Same seed, same log, each time, compiled and Python; the two paths to rounding."""
    runs = {}
    for compiled in (True, False):
        with kernels.forced(compiled):
            (r1, log1), (r2, log2) = _fly(name), _fly(name)
        assert log1.tobytes() == log2.tobytes() and r1.metrics == r2.metrics
        runs[compiled] = log1
    assert runs[True].shape == runs[False].shape
    scale = np.nanmax(np.abs(runs[False]), axis=0) + 1e-300
    assert (np.nanmax(np.abs(runs[True] - runs[False]), axis=0) <= 1e-6 * scale).all()
