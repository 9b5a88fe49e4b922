"""Wind in the truth plant: the standard's numbers, the Dryden gusts' statistics, the air-relative
physics, 1-cosine gusts, determinism, wind files, the truth log and the CLI."""

import json
import math

import numpy as np
import pytest
from conftest import PATIENCE_S
from test_plant import at_trim, settings, trim  # noqa: F401  (the plant tests' fixtures and trimmed plant)

from morph_core.longitudinal import derivatives, derivatives_in_wind, relative_state
from morph_core.simlink import ActuatorCommand
from sitl_plant import windcheck
from sitl_plant.plant import Plant, rk4_step
from sitl_plant.recorder import COLUMNS, WIND_COLUMNS, TruthRecorder, load_truth_log
from sitl_plant.wind import (
    FT_M,
    KNOT_M_S,
    POE_SIGMA_FT_S,
    SEVERITIES,
    Gust,
    WindError,
    WindModel,
    WindSettings,
    dryden_output,
    dryden_parameters,
    dryden_stationary,
    dryden_step,
    load_wind,
    shipped_winds,
    turbulence_rng,
)

DT_S = 0.01


def manoeuvre(k: int) -> ActuatorCommand:
    """Commands that keep the aircraft moving (a trim hides differences that a manoeuvre shows)."""
    t = k * DT_S
    return ActuatorCommand(-0.05 - 0.03 * math.sin(t), 45.0 + 15.0 * math.sin(t / 3.0), 0.2 + 0.2 * math.sin(t / 5.0))


# --- the standard's numbers --------------------------------------------------------------------
def test_low_altitude_model_follows_mil_f_8785c():
    h_ft = 500.0
    p = dryden_parameters(h_ft * FT_M, "moderate")
    k = 0.177 + 0.000823 * h_ft
    assert p.L_w_m == pytest.approx(h_ft * FT_M, rel=1e-12)  # L_w = h
    assert p.L_u_m == pytest.approx(h_ft / k**1.2 * FT_M, rel=1e-12)  # 944.6 ft
    assert p.sigma_w_m_s == pytest.approx(0.1 * 30.0 * KNOT_M_S, rel=1e-12)  # 0.1 W20, W20 = 30 kt
    assert p.sigma_u_m_s == pytest.approx(p.sigma_w_m_s / k**0.4, rel=1e-12)
    # at 1000 ft the fits meet the isotropic values: L_u = L_w = h, sigma_u = sigma_w
    top = dryden_parameters(1000.0 * FT_M, "light")
    assert top.L_u_m == pytest.approx(1000.0 * FT_M, rel=1e-3) and top.L_w_m == pytest.approx(1000.0 * FT_M)
    assert top.sigma_u_m_s == pytest.approx(top.sigma_w_m_s, rel=1e-3)
    assert top.sigma_w_m_s == pytest.approx(1.5 * KNOT_M_S)  # 0.1 x 15 kt
    # clipped at 10 ft, where L_w = h would vanish
    assert dryden_parameters(0.0, "severe").L_w_m == pytest.approx(10.0 * FT_M)


@pytest.mark.parametrize(
    "alt_ft, severity, sigma_ft_s",
    [(7500.0, "light", 6.7), (15000.0, "moderate", 8.0), (25000.0, "severe", 20.0), (35000.0, "moderate", 5.0)],
)
def test_medium_high_altitude_intensity_is_the_exceedance_curve(alt_ft, severity, sigma_ft_s):
    p = dryden_parameters(alt_ft * FT_M, severity)
    assert p.sigma_u_m_s == p.sigma_w_m_s == pytest.approx(sigma_ft_s * FT_M, rel=1e-12)
    assert p.L_u_m == p.L_w_m == pytest.approx(1750.0 * FT_M)


def test_the_flown_altitude_interpolates_the_curve():
    """5000 m = 16404 ft lies between the 15000 ft and 25000 ft points of Fig. 7."""
    f = (5000.0 / FT_M - 15000.0) / 10000.0
    for severity, (at15, at25) in (("light", (4.6, 2.7)), ("moderate", (8.0, 6.6)), ("severe", (22.1, 20.0))):
        assert dryden_parameters(5000.0, severity).sigma_w_m_s == pytest.approx((at15 + f * (at25 - at15)) * FT_M)
    assert dryden_parameters(5000.0, "moderate").sigma_w_m_s == pytest.approx(2.3785, abs=1e-4)


def test_between_1000_and_2000_ft_sigma_and_L_are_interpolated():
    low, high = dryden_parameters(1000.0 * FT_M, "moderate"), dryden_parameters(2000.0 * FT_M, "moderate")
    mid = dryden_parameters(1500.0 * FT_M, "moderate")
    for key, value in mid.as_dict().items():
        assert value == pytest.approx(0.5 * (low.as_dict()[key] + high.as_dict()[key]), rel=1e-12)
    assert high.L_w_m == pytest.approx(1750.0 * FT_M)
    # the 2000 ft value is the curve's, between its 1750 ft (9.6) and 3750 ft (10.6) points
    assert high.sigma_w_m_s == pytest.approx((9.6 + 0.125 * 1.0) * FT_M)


def test_severities_are_ordered_at_every_altitude():
    assert [SEVERITIES[s].exceedance for s in ("light", "moderate", "severe")] == [1e-2, 1e-3, 1e-5]
    for alt_m in np.linspace(0.0, 11000.0, 111):
        light, moderate, severe = (dryden_parameters(alt_m, s) for s in ("light", "moderate", "severe"))
        assert light.sigma_w_m_s < moderate.sigma_w_m_s < severe.sigma_w_m_s
        assert light.sigma_u_m_s < moderate.sigma_u_m_s < severe.sigma_u_m_s
    for curve in POE_SIGMA_FT_S.values():
        assert len(curve) == 12


# --- the gusts' statistics over a long run -------------------------------------------------------
@pytest.mark.parametrize("alt_m, airspeed_m_s", [(5000.0, 40.0), (300.0, 35.0)])
def test_gust_variance_and_correlation_time_match_the_model(alt_m, airspeed_m_s):
    """Goal: variance within 10 %, correlation time within 20 %, over a long run at 10 ms.

    256 stationary runs of 328 s (23.3 h of flight, about 6300 L_u/V at 5000 m): the variances'
    standard errors are under 2 %, so the 10 % tolerance is more than 5 of them; the fitted time
    constants scattered by 1.5-2.6 % (one standard deviation) over 8 seeds, so 20 % is more than 7
    (``sitl-plant wind-check --seeds 8``, numbers in docs/wind.md).
    A sigma off by sqrt(2) (a one- vs two-sided spectrum slip), a first-order w filter or an
    Euler discretization's variance error would each fail it.
    """
    p = dryden_parameters(alt_m, "moderate")
    c = windcheck.check(p, airspeed_m_s, seed=1)
    assert max(c["var_u_standard_error"], c["var_w_standard_error"]) < 0.10 / 5
    assert c["var_u_ratio"] == pytest.approx(1.0, abs=0.10) and c["var_w_ratio"] == pytest.approx(1.0, abs=0.10)
    assert c["T_u_ratio"] == pytest.approx(1.0, abs=0.20) and c["T_w_ratio"] == pytest.approx(1.0, abs=0.20)
    # and the autocorrelation itself, at a few lags
    T_u, T_w = c["T_u_s"], c["T_w_s"]
    for fraction in (0.5, 1.0, 2.0):
        assert c["rho_u"][round(fraction * T_u / DT_S)] == pytest.approx(math.exp(-fraction), abs=0.05)
    for fraction in (0.5, 1.0, 1.5):
        assert c["rho_w"][round(fraction * T_w / DT_S)] == pytest.approx(
            (1.0 - 0.5 * fraction) * math.exp(-fraction), abs=0.05
        )


def test_the_fit_finds_a_wrong_correlation_time():
    """The check can fail: an autocorrelation of the right shape with a 30 % longer time is found so."""
    tau = np.arange(2000) * DT_S
    assert windcheck.fitted_time_constant(
        windcheck.dryden_w_shape(tau / 6.5), DT_S, windcheck.dryden_w_shape, 5.0
    ) == pytest.approx(6.5, rel=1e-4)


def test_the_plants_wind_model_steps_the_same_filters():
    """WindModel (what the plant flies) is the filter functions above, on its own noise stream,
    with beta = V_a dt / L from the airspeed it is given."""
    model = WindModel(WindSettings(turbulence="moderate"), seed=5)
    rng = turbulence_rng(5)
    noise = rng.standard_normal(3 * 2000).reshape(-1, 3)
    eta = dryden_stationary(tuple(noise[0]))
    for k in range(1, 1500):
        airspeed, alt = 35.0 + 10.0 * math.sin(k / 200.0), 4990.0 + k * 0.01
        p = dryden_parameters(alt, "moderate")
        sample = model.sample(k * 10_000, alt, 0.0)
        assert (sample.gust_u_m_s, sample.gust_w_m_s) == dryden_output(eta, p)
        assert (sample.x_m_s, sample.z_m_s) == (sample.gust_u_m_s, -sample.gust_w_m_s)  # body = earth at theta = 0
        model.advance(airspeed, alt, DT_S)
        eta = dryden_step(eta, airspeed * DT_S / p.L_u_m, airspeed * DT_S / p.L_w_m, tuple(noise[k]))


# --- the air-relative physics --------------------------------------------------------------------
def test_with_no_wind_the_derivative_is_the_papers_eq_1(airframe):
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = (
            rng.uniform(25, 55),
            rng.uniform(-0.1, 0.3),
            rng.uniform(-0.3, 0.4),
            rng.uniform(-0.5, 0.5),
            rng.uniform(100, 10000),
        )
        u = (rng.uniform(-0.5, 0.5), rng.uniform(0, 100), rng.uniform(0, 1))
        assert derivatives_in_wind(airframe, x, *u, 0.0, 0.0) == pytest.approx(
            derivatives(airframe, x, *u), rel=1e-12, abs=1e-12
        )


def test_relative_state_round_trips_and_an_updraft_raises_alpha():
    x = (40.0, 0.05, 0.08, 0.01, 5000.0)
    back = relative_state(relative_state(x, 3.0, -2.0), -3.0, 2.0)
    assert back == pytest.approx(x, rel=1e-14, abs=1e-15)
    level = (40.0, 0.05, 0.05, 0.0, 5000.0)  # gamma = 0
    V_a, alpha_a, *_ = relative_state(level, 0.0, 2.0)  # 2 m/s updraft
    assert V_a == pytest.approx(math.hypot(40.0, 2.0)) and alpha_a == pytest.approx(0.05 + math.atan(2.0 / 40.0))
    V_a, alpha_a, *_ = relative_state(level, -5.0, 0.0)  # 5 m/s headwind
    assert V_a == pytest.approx(45.0) and alpha_a == pytest.approx(0.05)


def test_a_steady_wind_moves_the_ground_track_and_nothing_else(airframe, settings):
    """Galilean invariance: the air-relative flight in a steady horizontal wind is the still-air one;
    the ground track is shifted by w_x t (RK4 in other coordinates: equal to 1e-8, not bit for bit)."""
    still, windy = Plant(airframe, settings), Plant(airframe, settings, wind=WindSettings(along_track_m_s=-8.0))
    for k in range(2000):
        for p in (still, windy):
            p.set_demand(manoeuvre(k))
            p.step()
        assert windy.state == pytest.approx(still.state, rel=1e-9, abs=1e-9)
    assert max(abs(a - b) for a, b in zip(windy.state, still.state)) > 0.0  # not the same code path
    assert windy.track_m - still.track_m == pytest.approx(-8.0 * 20.0, abs=1e-6)


def test_a_vertical_wind_lifts_the_aircraft(airframe, settings, trim):
    """In a steady updraft the aircraft climbs with the air mass: h' = V_a sin(gamma_a) + w_z."""
    plant = at_trim(airframe, settings, trim, wind=WindSettings(vertical_m_s=1.0))
    assert plant.state == pytest.approx(trim.state, abs=1e-12)  # the initial state is air-relative
    plant.step()
    assert plant.state[4] - trim.state[4] == pytest.approx(1.0 * DT_S, rel=1e-3)


# --- discrete gusts ------------------------------------------------------------------------------
def test_a_timed_one_minus_cosine_gust_has_its_shape_peak_and_duration(airframe, settings, trim):
    gust = Gust(axis="z", amplitude_m_s=3.0, start_s=2.0, duration_s=4.0)
    plant = at_trim(airframe, settings, trim, wind=WindSettings(gusts=(gust,)))
    times, wz = [0.0], [plant.wind_sample.z_m_s]
    for _ in range(800):
        plant.step()
        times.append(plant.time_us / 1e6)
        wz.append(plant.wind_sample.z_m_s)
    t, wz = np.array(times), np.array(wz)
    inside = (t >= 2.0) & (t <= 6.0)
    assert np.all(wz[~inside] == 0.0)
    expected = 1.5 * (1.0 - np.cos(2.0 * np.pi * (t[inside] - 2.0) / 4.0))
    assert wz[inside] == pytest.approx(expected, abs=1e-12)
    assert wz.max() == pytest.approx(3.0, abs=1e-12) and t[wz.argmax()] == pytest.approx(4.0)
    assert plant.state[1] != trim.state[1]  # the aircraft felt it


def test_a_gust_given_by_length_is_flown_through_at_the_airspeed():
    """200 m at 40 m/s: 5 s, peak 250 steps after entry; the standard's half-length d_m = 100 m."""
    gust = Gust(axis="x", amplitude_m_s=-5.0, start_s=1.0, length_m=200.0)
    model = WindModel(WindSettings(gusts=(gust,)), seed=0)
    wx = []
    for k in range(1000):
        wx.append(model.sample(k * 10_000, 5000.0, 0.1).x_m_s)
        model.advance(40.0, 5000.0, DT_S)
    wx = np.array(wx)
    assert np.all(wx[:100] == 0.0) and np.all(wx[601:] == 0.0)
    assert wx[350] == pytest.approx(-5.0, abs=1e-12) and wx.min() == pytest.approx(-5.0, abs=1e-12)
    assert wx[100 + 50] == pytest.approx(-2.5 * (1.0 - math.cos(2.0 * math.pi * 0.1)), abs=1e-12)


def test_shear_is_linear_in_altitude():
    w = WindSettings(along_track_m_s=1.0, shear_per_s=-0.02, shear_ref_alt_m=5000.0)
    model = WindModel(w, seed=0)
    assert model.sample(0, 5000.0, 0.0).x_m_s == 1.0
    assert model.sample(0, 5200.0, 0.0).x_m_s == pytest.approx(1.0 - 4.0)
    assert model.sample(0, 4900.0, 0.3).x_m_s == pytest.approx(1.0 + 2.0)


# --- determinism and the still-air path -------------------------------------------------------------
def noisy(settings, seed):
    from dataclasses import replace

    return settings.with_changes(
        noise=replace(settings.noise, elevator_rad=0.01, throttle_pct=1.0, alpha_rad=0.001), seed=seed
    )


def flight(airframe, settings, wind, steps=600):
    plant = Plant(airframe, settings, wind=wind)
    rows = []
    for k in range(steps):
        plant.set_demand(manoeuvre(k))
        plant.step()
        rows.append(
            (
                *plant.state,
                plant.track_m,
                *vars(plant.applied).values(),
                plant.sample().alpha_rad,
                *(vars(plant.wind_sample).values() if wind else ()),
            )
        )
    return rows


def test_same_seed_same_gusts_other_seed_other_gusts(airframe, settings):
    moderate = load_wind("moderate")
    a, b = flight(airframe, noisy(settings, 7), moderate), flight(airframe, noisy(settings, 7), moderate)
    assert a == b
    assert flight(airframe, noisy(settings, 8), moderate) != a


def test_the_wind_does_not_change_the_plants_noise_draws(airframe, settings):
    """The turbulence has its own stream: the applied actuator noise is the same with and without wind."""
    still, windy = flight(airframe, noisy(settings, 7), None), flight(airframe, noisy(settings, 7), load_wind("severe"))
    applied = slice(6, 9)
    assert [r[applied] for r in still] == [r[applied] for r in windy]


def test_without_wind_the_plant_integrates_eq_1_bit_for_bit(airframe, settings):
    """No wind: the still-air path, exactly (an inertial path with w = 0 would differ in the last bits)."""
    plant = Plant(airframe, settings)
    y = (*settings.initial.state, 0.0)
    for k in range(500):
        cmd = manoeuvre(k)
        plant.set_demand(cmd)
        plant.step()

        def f(z, cmd=cmd):
            return (
                *derivatives(airframe, z[:5], cmd.elevator_rad, cmd.throttle_pct, cmd.xi),
                z[0] * math.cos(z[2] - z[1]),
            )

        y = rk4_step(f, y, DT_S)
        assert (*plant.state, plant.track_m) == y
    assert plant.wind_model is None and plant.wind_sample is None and plant.wind_stats() is None


# --- the truth log ----------------------------------------------------------------------------------
def record(path, plant, steps):
    rec = TruthRecorder(path, wind=plant.wind is not None)
    none = ActuatorCommand(math.nan, math.nan, math.nan)
    rec.record(plant.time_us, plant.state, plant.track_m, none, none, plant.wind_sample)
    for k in range(steps):
        plant.set_demand(manoeuvre(k))
        plant.step()
        rec.record(plant.time_us, plant.state, plant.track_m, plant.applied, plant.demand, plant.wind_sample)
    rec.close()
    return rec.path


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_truth_logs_with_and_without_wind_are_read_alike(airframe, settings, tmp_path, suffix):
    from gcs_tools.api import read_truth_rows

    old = record(tmp_path / f"old{suffix}", Plant(airframe, settings), 50)
    new = record(tmp_path / f"new{suffix}", Plant(airframe, settings, wind=load_wind("light")), 50)
    if suffix == ".csv":
        assert old.read_text().splitlines()[0] == ",".join(COLUMNS)  # the original columns, only
        assert new.read_text().splitlines()[0] == ",".join(COLUMNS + WIND_COLUMNS)
    a, b = load_truth_log(old), load_truth_log(new)
    assert set(a) == set(b) == set(COLUMNS + WIND_COLUMNS)
    assert all(len(v) == 51 for v in (*a.values(), *b.values()))
    assert not any(a[c].any() for c in WIND_COLUMNS)
    assert np.std(b["gust_u_m_s"]) > 0 and np.std(b["wind_z_m_s"]) > 0
    if suffix == ".csv":
        for path, cols in ((old, a), (new, b)):
            rows = read_truth_rows(path)
            assert all(np.array_equal(rows[c], cols[c], equal_nan=True) for c in cols)


def test_a_wind_truth_log_plots(airframe, settings, tmp_path):
    from gcs_tools.client.tlog import load_flight_columns
    from gcs_tools.plots import plot_flight

    path = record(tmp_path / "t.csv", Plant(airframe, settings, wind=load_wind("gust")), 30)
    png = plot_flight(load_flight_columns(path), tmp_path / "t.png", "wind")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_stats_report_sigma_and_L_as_flown(airframe, settings):
    """start: the first step's values; mean: over the steps (each as long), at the altitude and
    airspeed each step was flown at."""
    plant = Plant(airframe, settings, wind=load_wind("moderate"))
    flown = []
    for k in range(300):
        plant.set_demand(manoeuvre(k))
        V_a, h = plant.state[0], plant.state[4]
        p = dryden_parameters(h, "moderate")
        flown.append((p.sigma_u_m_s, p.sigma_w_m_s, p.L_u_m, p.L_w_m, p.L_u_m / V_a, p.L_w_m / V_a))
        plant.step()
    d = plant.wind_stats()["dryden"]
    keys = ("sigma_u_m_s", "sigma_w_m_s", "L_u_m", "L_w_m", "tau_u_s", "tau_w_s")
    assert d["steps"] == 300
    assert [d["start"][k] for k in keys] == list(flown[0])
    assert [d["mean"][k] for k in keys] == pytest.approx(np.mean(flown, axis=0).tolist(), rel=1e-12)
    assert [d["min"][k] for k in keys] == pytest.approx(np.min(flown, axis=0).tolist(), rel=1e-12)
    assert d["start"]["tau_u_s"] == pytest.approx(1750.0 * FT_M / 35.0, rel=1e-9)  # the paper's x_n(0): 35 m/s


# --- wind files ---------------------------------------------------------------------------------------
def test_shipped_winds_load():
    names = shipped_winds()
    assert {"calm", "light", "moderate", "severe", "gust", "headwind", "shear"} <= set(names)
    for name in names:
        assert load_wind(name).name == name
    assert load_wind("severe").turbulence == "severe" and load_wind("headwind").along_track_m_s < 0
    assert load_wind("gust").gusts[0].axis == "z" and load_wind("shear").shear_per_s != 0
    assert load_wind("calm") == WindSettings(name="calm")


ENTRY = '{{ value = {}, unit = "{}", source = "test" }}'
BAD_WINDS = [
    ("[steady]\nalong_track_m_s = " + ENTRY.format("nan", "m/s"), "finite"),
    ("[steady]\nalong_track_m_s = " + ENTRY.format("inf", "m/s"), "finite"),
    ("[steady]\nalong_track_m_s = " + ENTRY.format("500.0", "m/s"), "outside"),
    ("[steady]\nalong_track_m_s = " + ENTRY.format('"fast"', "m/s"), "expected a number"),
    ("[steady]\nalong_track_m_s = " + ENTRY.format("5.0", "kt"), "unit must be"),
    ('[steady]\nalong_track_m_s = { value = 5.0, unit = "m/s" }', "source"),
    ("[steady]\nalong_track_m_s = 5.0", "expected { value, unit, source }"),
    ("[steady]\nnorth_m_s = " + ENTRY.format("1.0", "m/s"), "unknown keys"),
    ("[storm]\nx = 1", "unknown wind sections"),
    ("steady = 3", "must be a table"),
    ("[turbulence]\nseverity = " + ENTRY.format('"extreme"', "-"), "one of light, moderate, severe"),
    ("[turbulence]\nseverity = " + ENTRY.format("3", "-"), "one of"),
    ("[shear]\ngradient_per_s = " + ENTRY.format("0.01", "1/s"), "needs both"),
    (
        "[[gust]]\naxis = "
        + ENTRY.format('"z"', "-")
        + "\namplitude_m_s = "
        + ENTRY.format("3.0", "m/s")
        + "\nstart_s = "
        + ENTRY.format("1.0", "s"),
        "exactly one of length_m and duration_s",
    ),
    (
        "[[gust]]\naxis = "
        + ENTRY.format('"y"', "-")
        + "\namplitude_m_s = "
        + ENTRY.format("3.0", "m/s")
        + "\nstart_s = "
        + ENTRY.format("1.0", "s")
        + "\nduration_s = "
        + ENTRY.format("2.0", "s"),
        "one of x, z",
    ),
    (
        "[[gust]]\naxis = "
        + ENTRY.format('"z"', "-")
        + "\namplitude_m_s = "
        + ENTRY.format("3.0", "m/s")
        + "\nstart_s = "
        + ENTRY.format("-1.0", "s")
        + "\nduration_s = "
        + ENTRY.format("2.0", "s"),
        "outside",
    ),
    (
        "[[gust]]\naxis = "
        + ENTRY.format('"z"', "-")
        + "\nstart_s = "
        + ENTRY.format("1.0", "s")
        + "\nlength_m = "
        + ENTRY.format("0.0", "m"),
        "amplitude_m_s",
    ),
    ("gust = [1, 2]", "must be a table"),
    ("gust = 4", "array of tables"),
    ("[steady\n", "not valid TOML"),
]


@pytest.mark.parametrize("text, fragment", BAD_WINDS)
def test_bad_wind_files_are_refused_with_a_message(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(WindError, match=fragment.replace("{", r"\{").replace("}", r"\}")):
        load_wind(path)


@pytest.mark.parametrize(
    "make, fragment",
    [
        (lambda: WindSettings(turbulence="extreme"), "turbulence must be one of"),
        (lambda: WindSettings(along_track_m_s=math.nan), "wind along_track_m_s = nan is outside"),
        (lambda: WindSettings(shear_per_s=2.0), "wind shear_per_s = 2 is outside"),
        (lambda: WindSettings(gusts=({"axis": "z"},)), "tuple of Gust"),
        (lambda: Gust(axis="y", amplitude_m_s=1.0, start_s=0.0, duration_s=1.0), "axis must be one of x, z"),
        (lambda: Gust(axis="x", amplitude_m_s=1.0, start_s=0.0), "exactly one of length_m and duration_s"),
        (lambda: Gust(axis="x", amplitude_m_s=1.0, start_s=0.0, length_m=10.0, duration_s=1.0), "exactly one"),
        (lambda: Gust(axis="x", amplitude_m_s=1.0, start_s=0.0, duration_s=math.inf), "outside"),
    ],
)
def test_winds_built_in_python_are_checked_too(make, fragment):
    with pytest.raises(WindError, match=fragment):
        make()


def test_bad_wind_names_and_files(tmp_path):
    with pytest.raises(WindError, match="unknown wind 'hurricane'; shipped: calm"):
        load_wind("hurricane")
    with pytest.raises(WindError, match="file not found"):
        load_wind(tmp_path / "none.toml")
    garbage = tmp_path / "garbage.toml"
    garbage.write_bytes(bytes(range(256)))
    with pytest.raises(WindError, match="not valid TOML"):
        load_wind(garbage)


# --- the command line -------------------------------------------------------------------------------
def fly_plant_process(tmp_path, name: str, steps: int, *args: str) -> list[float]:
    """``sitl-plant run`` in lockstep for ``steps`` commands; the airspeeds it sent back."""
    from gcs_tools.sitl.launch import PlantProcess
    from gcs_tools.sitl.simclient import SimClient

    sensed = []
    with PlantProcess(
        *args,
        "--log",
        str(tmp_path / f"{name}.csv"),
        "--stats-json",
        str(tmp_path / f"{name}.json"),
        "--max-steps",
        str(steps),
    ) as plant:
        with SimClient.from_endpoint(plant.endpoint, timeout_s=PATIENCE_S) as client:
            client.hello()
            for k in range(steps):
                sensed.append(client.step(ActuatorCommand(-0.1, 40.0 + 10.0 * math.sin(k / 50.0), 0.2)).airspeed_m_s)
        plant.proc.wait(PATIENCE_S)  # it ends on its own after --max-steps; stop() would SIGTERM a slow one
        code, _ = plant.stop()
    assert code == 0
    return sensed


@pytest.mark.process
def test_sitl_plant_run_flies_the_wind_logs_it_and_reports_it(tmp_path):
    steps = 300
    sensed = fly_plant_process(tmp_path, "a", steps, "--wind", "moderate", "--seed", "3")
    truth = load_truth_log(tmp_path / "a.csv")
    assert len(truth["time_s"]) == steps + 1 and np.std(truth["gust_w_m_s"]) > 0
    # the pitot reads the air-relative V (to the wire's cm/s); the ground speed is sigma_u ~ 2 m/s away
    assert sensed == pytest.approx(list(truth["V_m_s"][1:]), abs=0.006)
    wind = json.loads((tmp_path / "a.json").read_text())["wind"]
    start = dryden_parameters(4990.0, "moderate")
    assert wind["name"] == "moderate" and wind["dryden"]["steps"] == steps
    assert wind["dryden"]["start"]["sigma_w_m_s"] == pytest.approx(start.sigma_w_m_s)
    assert wind["dryden"]["start"]["tau_u_s"] == pytest.approx(start.L_u_m / 35.0)
    assert wind["gust_rms_m_s"]["samples"] == steps + 1
    # lockstep: the same seed flies the same turbulence, byte for byte
    fly_plant_process(tmp_path, "b", steps, "--wind", "moderate", "--seed", "3")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_morph_gcs_sitl_hands_the_wind_to_its_plants(tmp_path, monkeypatch):
    from gcs_tools.sitl.commands import _wind_args

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.toml").write_text("")
    assert _wind_args(None) == []
    assert _wind_args("light") == ["--wind", "light"]
    assert _wind_args("mine.toml") == ["--wind", str(tmp_path / "mine.toml")]  # the children may run elsewhere
    with pytest.raises(WindError, match="unknown wind"):
        _wind_args("hurricane")
