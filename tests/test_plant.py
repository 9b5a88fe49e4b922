"""The truth plant's physics, actuators and noise, in process (no sockets)."""

import math

import numpy as np
import pytest

from morph_core.simlink import ActuatorCommand
from morph_core.trim import trim_level
from sitl_plant.plant import Plant, PlantDiverged, rk4_step
from sitl_plant.settings import InitialState, SettingsError, load_settings


@pytest.fixture(scope="module")
def settings():
    return load_settings()


@pytest.fixture(scope="module")
def trim(airframe):
    return trim_level(airframe, 40.0, 5000.0, 0.2)


def at_trim(airframe, settings, trim, wind=None, **changes):
    V, alpha, theta, q, h = trim.state
    initial = InitialState(V, alpha, theta, q, h, 0.2)
    plant = Plant(airframe, settings.with_changes(initial=initial, **changes), wind=wind)
    plant.set_demand(ActuatorCommand(trim.elevator_rad, trim.throttle_pct, 0.2))
    return plant


def test_defaults_are_the_papers_initial_state(settings):
    assert settings.initial.state == (35.0, 0.1968, 0.1729, 0.0, 4990.0)
    assert settings.step_us == 10_000


def test_trim_holds_for_a_minute(airframe, settings, trim):
    plant = at_trim(airframe, settings, trim)
    for _ in range(6000):
        plant.step()
    V, alpha, theta, q, h = plant.state
    assert abs(V - 40.0) < 1e-6 and abs(h - 5000.0) < 1e-6 and abs(q) < 1e-8
    # along-track distance is V * t in level flight
    assert plant.track_m == pytest.approx(40.0 * 60.0, rel=1e-9)


def test_rk4_is_fourth_order():
    # y' = -y: error ratio for halving h is 2^4.
    def err(h):
        y = (1.0,)
        for _ in range(round(1.0 / h)):
            y = rk4_step(lambda v: (-v[0],), y, h)
        return abs(y[0] - math.exp(-1.0))

    assert err(0.1) / err(0.05) == pytest.approx(16.0, rel=0.05)


def test_step_convergence_on_the_aircraft(airframe, settings):
    """Halving the step changes the 5 s trajectory by ~1/16 as much (RK4)."""

    def run(step_s):
        p = Plant(airframe, settings.with_changes(step_s=step_s))
        p.set_demand(ActuatorCommand(-0.25, 50.0, 0.2))
        for _ in range(round(5.0 / step_s)):
            p.step()
        return np.array(p.state)

    a, b, c = run(0.02), run(0.01), run(0.005)
    ratio = np.linalg.norm(a - b) / np.linalg.norm(b - c)
    assert 12 < ratio < 20


def test_commands_are_clamped_and_nan_holds_last_value(airframe, settings):
    p = Plant(airframe, settings)
    d = p.set_demand(ActuatorCommand(-2.0, 150.0, 0.5))
    assert (d.elevator_rad, d.throttle_pct, d.xi) == (-0.7, 100.0, 0.5)
    assert p.faults.out_of_range_commands == 1
    d = p.set_demand(ActuatorCommand(math.nan, math.inf, 0.4))
    assert (d.elevator_rad, d.throttle_pct, d.xi) == (-0.7, 100.0, 0.4)
    assert p.faults.nonfinite_commands == 1


def test_span_rate_limit(airframe, settings):
    p = Plant(airframe, settings)
    p.set_demand(ActuatorCommand(-0.2, 40.0, 1.0))
    for _ in range(100):  # 1 s at 0.25/s
        p.step()
    assert p.applied.xi == pytest.approx(0.2 + 0.25, abs=1e-12)


def test_fixed_span_ignores_span_commands(airframe, settings):
    p = Plant(airframe, settings.with_changes(xi_fixed=0.6))
    p.set_demand(ActuatorCommand(-0.2, 40.0, 0.0))
    p.step()
    assert p.applied.xi == 0.6


def test_first_order_lag(airframe, settings):
    from dataclasses import replace

    act = replace(settings.actuators, throttle_lag_s=0.5)
    p = Plant(airframe, settings.with_changes(actuators=act))
    p.set_demand(ActuatorCommand(0.0, 0.0, 0.2))
    p.step()
    p.set_demand(ActuatorCommand(0.0, 100.0, 0.2))
    for _ in range(50):  # one time constant
        p.step()
    assert p.applied.throttle_pct == pytest.approx(100 * (1 - math.exp(-1)), rel=1e-9)


def noisy(settings, seed):
    from dataclasses import replace

    n = replace(settings.noise, elevator_rad=0.01, alpha_rad=0.001)
    return settings.with_changes(noise=n, seed=seed)


def test_noise_is_seeded(airframe, settings, trim):
    def run(seed):
        p = at_trim(airframe, noisy(settings, seed), trim)
        out = []
        for _ in range(200):
            p.step()
            out.append(p.sample().alpha_rad)
        return out, p.state

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_noise_is_off_by_default(airframe, settings, trim):
    p = at_trim(airframe, settings, trim)
    p.step()
    assert p.sample().state == pytest.approx(p.state, abs=0)


def test_sensor_noise_does_not_touch_truth(airframe, settings, trim):
    from dataclasses import replace

    only_sensor = settings.with_changes(noise=replace(settings.noise, alt_m=5.0), seed=1)
    a, b = at_trim(airframe, only_sensor, trim), at_trim(airframe, settings, trim)
    for _ in range(100):
        a.step()
        b.step()
    assert a.state == b.state
    assert a.sample().alt_m != b.sample().alt_m


def test_ground_impact_is_reported(airframe, settings):
    p = Plant(airframe, settings.with_changes(initial=InitialState(35.0, 0.0, -0.5, 0.0, 5.0, 0.2)))
    p.set_demand(ActuatorCommand(0.0, 0.0, 0.2))
    with pytest.raises(PlantDiverged, match="hit the ground"):
        for _ in range(1000):
            p.step()


@pytest.mark.parametrize("changes", [dict(step_s=0.0), dict(step_s=0.0100005), dict(xi_fixed=1.5), dict(seed=-1)])
def test_bad_settings_are_refused(settings, changes):
    with pytest.raises(SettingsError):
        settings.with_changes(**changes)


def test_override_file(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[actuators]\nspan_rate_limit_per_s = { value = 0.5, unit = "1/s", source = "test" }\n')
    assert load_settings(f).actuators.span_rate_limit_per_s == 0.5
    f.write_text('[actuators]\nspan_rate = { value = 0.5, unit = "1/s", source = "test" }\n')
    with pytest.raises(SettingsError, match="unknown"):
        load_settings(f)
    f.write_text('[actuators]\nspan_rate_limit_per_s = { value = 30, unit = "deg/s", source = "test" }\n')
    with pytest.raises(SettingsError, match="unit"):
        load_settings(f)
