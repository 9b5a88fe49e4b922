"""The scenarios' per-seed dispersion of the initial state: one-line errors for bad tables, seed 0 the
nominal start, the same seed the same start and flight bit for bit, other seeds other flights, the draws'
spread as stated, and the plant process given exactly the dispersed start."""

from dataclasses import replace

import numpy as np
import pytest
from test_scenarios import PAPER

from gcs_tools.scenarios import ScenarioError, fly, load_scenario, load_suite
from gcs_tools.scenarios.scenario import DISPERSION_KEYS, DISPERSION_TRUNCATION, read_scenario_file, settings_text
from sitl_plant.settings import load_settings

GOOD = '\n[dispersion]\nairspeed_m_s = { value = 0.5, unit = "m/s", source = "x" }\n'

HOSTILE = {
    "negative": GOOD.replace("0.5", "-0.5"),
    "nan": GOOD.replace("0.5", "nan"),
    "inf": GOOD.replace("0.5", "inf"),
    "too large": GOOD.replace("0.5", "6.0"),
    "a string": GOOD.replace("0.5", '"wide"'),
    "a bool": GOOD.replace("0.5", "true"),
    "wrong unit": GOOD.replace('"m/s"', '"km/h"'),
    "no source": GOOD.replace(', source = "x"', ""),
    "bare number": "\n[dispersion]\nairspeed_m_s = 0.5\n",
    "unknown key": '\n[dispersion]\nspan = { value = 0.1, unit = "-", source = "x" }\n',
    "not a table": "dispersion = 3\n",
    "alt too large": '\n[dispersion]\nalt_m = { value = 1e6, unit = "m", source = "x" }\n',
    "q wrong unit": '\n[dispersion]\nq_rad_s = { value = 0.01, unit = "deg/s", source = "x" }\n',
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_bad_dispersion_is_one_line_naming_the_file_and_key(tmp_path, case):
    p = tmp_path / "s.toml"
    p.write_text(HOSTILE[case] + PAPER if case == "not a table" else PAPER + HOSTILE[case])
    with pytest.raises(ScenarioError) as info:
        read_scenario_file(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg and "dispersion" in msg, msg


def test_every_full_suite_scenario_has_seeds_that_differ():
    """Every class of the full suite gets 20 different flights from 20 seeds (noise, turbulence or dispersion)."""
    assert all(s.seeded for s in load_suite("full"))


def test_seed_0_is_the_nominal_start_and_other_seeds_are_drawn_from_their_own_stream(tmp_path):
    s = load_scenario("paper")
    assert s.dispersed(0) is s
    a, b, c = s.dispersed(7), s.dispersed(7), s.dispersed(8)
    assert a == b and a.plant.initial != c.plant.initial
    assert a.plant.initial != s.plant.initial and a.plant.initial.span == s.plant.initial.span
    assert a.plant.seed == s.plant.seed  # the noise stream is the cell's, not the draw's
    # a key without sigma stays put; adding one does not move the others' draws
    only_v = replace(s, dispersion=(("airspeed_m_s", 0.5),))
    assert only_v.dispersed(7).plant.initial.alt_m == s.plant.initial.alt_m
    assert only_v.dispersed(7).plant.initial.airspeed_m_s == a.plant.initial.airspeed_m_s
    # the plant process reads exactly the dispersed start from the settings file it is given
    (tmp_path / "plant.toml").write_text(settings_text(a.plant))
    assert load_settings(tmp_path / "plant.toml").initial == a.plant.initial


def test_the_draws_have_the_stated_spread_clipped_at_three_sigma():
    s = load_scenario("paper")
    sigma = dict(s.dispersion)
    assert set(sigma) == set(DISPERSION_KEYS)
    base = s.plant.initial
    offsets = np.array(
        [
            [getattr(s.dispersed(k).plant.initial, key) - getattr(base, key) for key in DISPERSION_KEYS]
            for k in range(1, 2001)
        ]
    )
    sd = np.array([sigma[key] for key in DISPERSION_KEYS])
    assert (np.abs(offsets) <= DISPERSION_TRUNCATION * sd * (1 + 1e-12)).all()
    assert offsets.std(axis=0) == pytest.approx(sd, rel=0.08)  # 2000 draws: ~1.6 % standard error
    assert np.abs(offsets.mean(axis=0)).max() < (0.1 * sd).max()
    assert abs(np.corrcoef(offsets[:, 0], offsets[:, 4])[0, 1]) < 0.1


def test_the_same_seed_flies_the_same_flight_and_another_seed_another():
    s = replace(load_scenario("speed-step-30-50"), duration_s=4.0)
    nominal = fly(replace(s, dispersion=()), "lqr_span_input", 0, trajectory=True)
    zero = fly(s, "lqr_span_input", 0, trajectory=True)
    assert zero.metrics == nominal.metrics  # seed 0: the scenario as written, bit for bit
    assert all(np.array_equal(zero.trajectory[k], nominal.trajectory[k], equal_nan=True) for k in nominal.trajectory)
    a, b, c = (fly(s, "lqr_span_input", k, trajectory=True) for k in (3, 3, 4))
    assert a.metrics == b.metrics
    assert all(np.array_equal(a.trajectory[k], b.trajectory[k], equal_nan=True) for k in a.trajectory)
    assert a.metrics["J"] != c.metrics["J"] and a.metrics["J"] != zero.metrics["J"]
    assert a.trajectory["V_m_s"][0] == s.dispersed(3).plant.initial.airspeed_m_s


@pytest.mark.slow
def test_a_dispersed_seed_flies_the_same_start_through_mavlink():
    """The MAVLink plant gets the seed's dispersed start in its settings file: the truth log starts there,
    and J agrees with the in-process flight as for any cell (the sim link's quantization only)."""
    s = replace(load_scenario("speed-step-30-50"), duration_s=6.0)
    a = fly(s, "lqr_span_input", 3)
    b = fly(s, "lqr_span_input", 3, through="mavlink", trajectory=True)
    start = s.dispersed(3).plant.initial
    assert start.airspeed_m_s != s.plant.initial.airspeed_m_s
    assert (b.trajectory["V_m_s"][0], b.trajectory["alt_m"][0]) == (start.airspeed_m_s, start.alt_m)
    assert b.metrics["J"] == pytest.approx(a.metrics["J"], rel=5e-3)
